"""
Baselines for reward-free pre-training, run in the same harness as SEMDICE (docs/guide/evaluation.rst).

* :class:`APT`: SB3 ``SAC`` on APT's particle-based intrinsic reward (Liu & Abbeel, 2021, as in URLB),
  r(s) = log(c + mean distance from s to its k nearest neighbours among the sampled batch),
  computed at sample time by :class:`APTReplayBuffer`. It maximises the entropy of the replay
  buffer's states, the objective SEMDICE's paper argues is biased.
* :class:`CIC`: Contrastive Intrinsic Control (Laskin et al., 2022), SB3 ``SAC`` on a skill-conditioned policy
  with APT's reward in a learned embedding, whose encoders learn a contrastive loss between transitions and
  skills; :func:`sac_from_cic` hands its actor, one skill fixed, to a plain ``SAC``.
* :class:`RandomPolicy`: uniformly random actions behind SB3's ``predict`` signature.
"""

from sb3_semdice.baselines.apt import APT, APTReplayBuffer
from sb3_semdice.baselines.cic import CIC, CICEncoders, CICPolicy, CICReplayBuffer, sac_from_cic, sac_policy_from_cic
from sb3_semdice.baselines.random_policy import RandomPolicy

__all__ = [
    "APT",
    "CIC",
    "APTReplayBuffer",
    "CICEncoders",
    "CICPolicy",
    "CICReplayBuffer",
    "RandomPolicy",
    "sac_from_cic",
    "sac_policy_from_cic",
]
