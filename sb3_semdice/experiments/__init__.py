"""
The experiments that the scripts under ``scripts/`` run, one module per experiment: the pre-training benchmark
(``pretraining``), the choice of SEMDICE's defaults on it (``tuning``), its ablations (``ablations``), the throughput
benchmark (``throughput``, its tables and figures in ``throughput_report``), the fine-tuning study; and what they
share: the grid runner (serial or on Ray) with its per-run cache (``grid``), the class defaults that key the caches
(``defaults``), the training-statistics callback (``callbacks``) and the plotting helpers (``plotting``).
"""
