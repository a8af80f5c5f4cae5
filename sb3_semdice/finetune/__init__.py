"""
Fine-tuning from SEMDICE: hand a pre-trained SEMDICE actor to an ordinary SB3 ``SAC``, ``TD3`` or ``DDPG``
for a downstream task (:mod:`~sb3_semdice.finetune.handoff`), warm-start it
(:mod:`~sb3_semdice.finetune.warm_start`), hand it the pre-training's data relabelled for the task
(:mod:`~sb3_semdice.finetune.prior_data`), with the settings of sb3-semdice's hyperparameter files
(:mod:`~sb3_semdice.finetune.hyperparams`), or let the critic choose between the pre-trained actor and a learner
(:mod:`~sb3_semdice.finetune.expansion`), from Python or the command line (:mod:`~sb3_semdice.finetune.cli`)::

    python -m sb3_semdice.finetune --pretrained semdice_walker.zip --algo sac --env urlb/walker-walk-v0 -n 100000
"""

from sb3_semdice.finetune.cli import add_warm_start_arguments, main, parse_args, warm_start_from_args
from sb3_semdice.finetune.expansion import ExpansionSAC
from sb3_semdice.finetune.handoff import finetune_kwargs, init_from_semdice, make_finetune_model
from sb3_semdice.finetune.hyperparams import algorithm_kwargs, hyperparams_folder, read_hyperparams
from sb3_semdice.finetune.pretrained import (
    ALGOS,
    PretrainedActor,
    check_pretrained,
    load_pretrained,
    load_semdice,
    resolve_algo,
)
from sb3_semdice.finetune.prior_data import PriorDataMixin, load_prior_buffer, prior_replay_buffer
from sb3_semdice.finetune.settings import ANCHORS, PriorData, WarmStart
from sb3_semdice.finetune.warm_start import (
    WARM_START_CLASSES,
    WarmStartDDPG,
    WarmStartSAC,
    WarmStartTD3,
    warm_start_class,
)

__all__ = [
    "ALGOS",
    "ANCHORS",
    "WARM_START_CLASSES",
    "ExpansionSAC",
    "PretrainedActor",
    "PriorData",
    "PriorDataMixin",
    "WarmStart",
    "WarmStartDDPG",
    "WarmStartSAC",
    "WarmStartTD3",
    "add_warm_start_arguments",
    "algorithm_kwargs",
    "check_pretrained",
    "finetune_kwargs",
    "hyperparams_folder",
    "init_from_semdice",
    "load_pretrained",
    "load_prior_buffer",
    "load_semdice",
    "main",
    "make_finetune_model",
    "parse_args",
    "prior_replay_buffer",
    "read_hyperparams",
    "resolve_algo",
    "warm_start_class",
    "warm_start_from_args",
]
