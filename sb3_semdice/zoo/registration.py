"""SEMDICE's entries in rl_zoo3's tables of algorithms, samplers and converters."""

from __future__ import annotations

from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS

from sb3_semdice.semdice import SEMDICE
from sb3_semdice.zoo.hyperparams_opt import convert_semdice_params, sample_semdice_params

# The name of SEMDICE in rl_zoo3: ``--algo semdice``, ``logs/semdice/...``, ``hyperparams/semdice.yml``.
ALGO = "semdice"


def register() -> None:
    """
    Add SEMDICE to rl_zoo3's algorithm table (``rl_zoo3.ALGOS``, the same dict as ``rl_zoo3.utils.ALGOS``)
    and its ``-optimize`` sampler and ``--trial-id`` converter tables. Idempotent.
    rl_zoo3's scripts read ``ALGOS`` when they build their argument parser, so this must run before.
    """
    ALGOS[ALGO] = SEMDICE
    HYPERPARAMS_SAMPLER[ALGO] = sample_semdice_params
    HYPERPARAMS_CONVERTER[ALGO] = convert_semdice_params
