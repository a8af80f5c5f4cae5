"""sb3-semdice: SEMDICE, off-policy state-entropy maximisation, as a Stable-Baselines3 algorithm."""

from sb3_semdice.common.buffers import DICEReplayBuffer, DictDICEReplayBuffer
from sb3_semdice.semdice import SEMDICE
from sb3_semdice.version import __version__

__all__ = ["SEMDICE", "DICEReplayBuffer", "DictDICEReplayBuffer", "__version__"]
