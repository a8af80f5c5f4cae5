from sb3_semdice.semdice.policies import MlpPolicy, MultiInputPolicy, SEMDICEPolicy
from sb3_semdice.semdice.semdice import SEMDICE

__all__ = ["SEMDICE", "MlpPolicy", "MultiInputPolicy", "SEMDICEPolicy"]
