"""
rl_zoo3 integration: ``semdice-zoo {train,enjoy,record_video}`` (or ``python -m sb3_semdice.zoo ...``)
runs rl_zoo3's own scripts with SEMDICE in its algorithm table and the URLB ids registered.

* hyperparameters: ``hyperparams/<algo>.yml`` of this project, in rl_zoo3's format, unless ``-conf`` is given;
* SEMDICE is evaluated and tuned by the state entropy of its policy (:class:`SEMDICEExperimentManager`),
  with the search space of :func:`sample_semdice_params`;
* ``train --pretrained SEMDICE.zip`` starts SAC/TD3/DDPG from a pre-trained SEMDICE actor.

Importing this package registers SEMDICE in rl_zoo3 (:func:`register`) for use from Python.
"""

from sb3_semdice.zoo.callbacks import EntropyTrialEvalCallback
from sb3_semdice.zoo.cli import default_conf_file, main
from sb3_semdice.zoo.exp_manager import SEMDICEExperimentManager
from sb3_semdice.zoo.hyperparams_opt import convert_semdice_params, sample_semdice_params
from sb3_semdice.zoo.registration import ALGO, register

register()

__all__ = [
    "ALGO",
    "EntropyTrialEvalCallback",
    "SEMDICEExperimentManager",
    "convert_semdice_params",
    "default_conf_file",
    "main",
    "register",
    "sample_semdice_params",
]
