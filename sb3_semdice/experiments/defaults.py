"""
The class defaults that every cached run's configuration holds, so that a cache is not reused once a default
changes.
"""

from __future__ import annotations

import inspect
from typing import Any

from sb3_semdice.semdice.policies import SEMDICEPolicy
from sb3_semdice.semdice.semdice import SEMDICE

# Evaluation rollouts use a seed apart from the training seed, so that no evaluation replays a training episode.
EVAL_SEED_OFFSET = 10_000
# Keywords added after runs were cached, each with its default, which does what those runs did without it (SAC's
# tau and n_steps, accepted only at values that change nothing; the pixel knobs, which state observations ignore).
# They are left out of a configuration while they hold that default, so that the caches made before them stay valid.
NEUTRAL_ADDITIONS: dict[str, dict[str, Any]] = {
    "SEMDICE": {"tau": None, "n_steps": 1},
    "SEMDICEPolicy": {"random_shift": 0, "knn_features": "auto"},
}


def class_defaults(cls: type[Any]) -> dict[str, Any]:
    """:return: the keyword defaults of ``cls``'s constructor, JSON-able (a class by its name)"""
    return {
        name: parameter.default
        if isinstance(parameter.default, (str, int, float, bool, type(None)))
        else repr(parameter.default)
        for name, parameter in inspect.signature(cls.__init__).parameters.items()
        if parameter.default is not inspect.Parameter.empty
    }


def semdice_defaults(kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    SEMDICE's and its policy's defaults, except those ``kwargs`` replace: part of each SEMDICE run's configuration,
    so that a cached run is not reused once a default it ran with changes.

    :param kwargs: SEMDICE's keywords (with ``policy_kwargs``)
    """
    kwargs = kwargs or {}
    defaults = {"SEMDICE": class_defaults(SEMDICE), "SEMDICEPolicy": class_defaults(SEMDICEPolicy)}
    for cls, given in (("SEMDICE", kwargs), ("SEMDICEPolicy", kwargs.get("policy_kwargs", {}))):
        neutral = NEUTRAL_ADDITIONS[cls]
        defaults[cls] = {
            name: value
            for name, value in defaults[cls].items()
            if name not in given and not (name in neutral and value == neutral[name])
        }
    return defaults
