"""
The fine-tuning study: SAC fine-tuned on URLB's tasks from reward-free pre-trainings (SEMDICE's, APT's, CIC's),
through the actor hand-off, the data hand-off or both, against SAC from scratch.

Its arms, configuration and run keys are in :mod:`~sb3_semdice.experiments.finetuning.config`, its cached runs in
:mod:`~sb3_semdice.experiments.finetuning.runs`, the whole study and its results in
:mod:`~sb3_semdice.experiments.finetuning.results`, their report in :mod:`~sb3_semdice.experiments.finetuning.report`,
and the warm start's tuning in :mod:`~sb3_semdice.experiments.finetuning.tuning`.
"""
