"""
What the benchmark and study scripts under ``scripts/`` share: the pre-training benchmark, the fine-tuning study,
the grid runner (serial or on Ray) with its per-run cache, and the plotting helpers.
"""
