"""
Contrastive Intrinsic Control (CIC; Laskin et al., 2022, "CIC: Contrastive Intrinsic Control for Unsupervised Skill
Discovery") as a reward-free pre-training baseline, and the hand-off of its actor, one skill fixed, to a plain SB3
``SAC`` for a downstream task (:func:`~sb3_semdice.baselines.sac_from_cic`).

Taken from the authors' code, github.com/rll-research/cic, ``agent/cic.py`` and ``agent/cic.yaml`` (built on URLB's
``agent/ddpg.py``):

* Skills z ~ U[0, 1]^64 (``skill_dim: 64``), drawn at every episode start and every 50 steps
  (``update_skill_every_step: 50``) and stored with each transition; the actor and the critic see [s; z].
* Three encoders into a space of ``skill_dim`` dimensions, each an MLP with two hidden layers of 1024 units and ReLU
  (``hidden_dim: 1024``): a state encoder (``state_net``) applied to s and to s', a transition encoder of the pair
  of state embeddings (``pred_net``) and a skill encoder (``skill_net``, ``project_skill: true``). The authors'
  ``next_state_net`` is built but never called: s' goes through the state encoder, as here.
* The contrastive loss (``compute_cpc_loss``): with unit-normalised skill embeddings q_i and transition embeddings
  k_j of a batch, the mean of -log[exp(q_i . k_i / T) / sum_{j != i} exp(q_i . k_j / T)] with temperature T = 0.5
  (``temp``), one step of its own Adam optimiser per update (``update_rep: true``), at the rate of the other
  networks (``lr: 1e-4`` for all of them there).
* The intrinsic reward, the authors' "knn" reward (``compute_apt_reward``): APT's particle entropy,
  log(1 + mean distance to the k = 16 nearest neighbours in the batch / a running scale), in the state encoder's
  embedding of the next observation s' (they pass ``next_obs`` as both the points and the neighbours), not in the
  transition embedding's space. The actor learns from this reward alone: the contrastive reward
  (``compute_intr_reward``, scaled by ``scale``) is defined but unused in pre-training.
* Fine-tuning fixes one skill, 0.5 in every dimension (``init_meta`` when not reward-free; the paper's choice of a
  skill by a grid sweep or CEM is not in the code): the default of :func:`~sb3_semdice.baselines.sac_from_cic`.

Where this departs from them:

* SB3's ``SAC`` learns the skill-conditioned policy instead of their DDPG, as for
  :class:`~sb3_semdice.baselines.APT`, with 1-step returns (their ``nstep: 3`` would sum stored env rewards) and
  SAC's defaults for the settings the harness gives every method alike. Theirs, to pass as SAC arguments:
  ``batch_size=1024``, ``learning_rate=1e-4``, ``tau=0.01``, ``train_freq=2``, hidden layers of 1024.
* A skill lasts 50 steps from its draw, and an episode start draws a new one; theirs are redrawn at every
  50th step of the run and at episode starts, which agree with this for their 1000-step episodes.
* Each contrastive step draws a batch of its own, before SAC's updates; theirs uses the update's batch.
* The reward is :class:`~sb3_semdice.baselines.APTReplayBuffer`'s: the neighbours leave out s' itself (their 16
  include it, at distance 0), the distances are divided by their running RMS (theirs by a running variance) and
  are not clipped (theirs subtract 0.0005, floored at 0).
* The denominator sums over j != i exactly, by a log-sum-exp with the positive pair masked; theirs sums over all j
  and subtracts e^(1/T), the largest value the positive term can take, then clamps at 1e-6.
* The networks keep PyTorch's initialisation (theirs is orthogonal).
* :func:`~sb3_semdice.baselines.sac_from_cic` hands off the actor only; theirs also copies the critic's first
  layer (``init_critic``).

The skill reaches the networks through their input, not through the environment:
:class:`~sb3_semdice.baselines.CICPolicy` is SB3's ``SACPolicy`` built on the observation space extended by the
skill, and :class:`~sb3_semdice.baselines.CICReplayBuffer` keeps each transition's skill beside it and samples
[s; z] and [s'; z]. The model's own observation space stays the environment's, so ``set_env``,
``CIC.load(path, env)``, the evaluation code and the downstream tasks see the task's observations, and
:meth:`CIC.predict <sb3_semdice.baselines.CIC.predict>` appends the current skill (or one it is given). A wrapper
appending z to the env's observations would instead put z in the model's observation space and make every caller
supply it. The encoders are a module of the policy, so SB3's ``save`` and ``CIC.load`` keep them with the actor
and the critic, and their optimiser is saved beside the others.
"""

from sb3_semdice.baselines.cic.buffers import CICReplayBuffer, SkillTransitions
from sb3_semdice.baselines.cic.cic import CIC
from sb3_semdice.baselines.cic.handoff import FINETUNING_SKILL, sac_from_cic, sac_policy_from_cic
from sb3_semdice.baselines.cic.policies import CICEncoders, CICPolicy

__all__ = [
    "CIC",
    "FINETUNING_SKILL",
    "CICEncoders",
    "CICPolicy",
    "CICReplayBuffer",
    "SkillTransitions",
    "sac_from_cic",
    "sac_policy_from_cic",
]
