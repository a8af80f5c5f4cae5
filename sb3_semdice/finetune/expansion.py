"""
Policy expansion: fine-tuning in which the downstream critic decides, state by state, between the frozen pre-trained
actor and a learner.

A pre-trained actor can be right or wrong for a downstream task, and nobody knows which before the task's own
rewards say so. The warm start keeps the prior; the plain hand-off keeps nothing. Here the prior stays, frozen, beside
SAC's own actor (the learner). At every step both propose an action and the critic's values of the two proposals
decide which one is executed: drawn from a softmax of the two values while collecting data, the higher one at
evaluation. Only the learner and the critic train, off-policy on everything both actors collected, so where the
prior is better the critic keeps choosing it, and where it is worse the learner takes over as soon as the critic
can tell.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, PyTorchObs
from stable_baselines3.sac.policies import MultiInputPolicy, SACPolicy

from sb3_semdice.common.files import AtomicSave
from sb3_semdice.common.validation import is_real
from sb3_semdice.finetune.pretrained import Pretrained, load_pretrained

# A softmax of the two values' difference relative to their size: Q of dm-control tasks runs up to ~100, so a fixed
# temperature on raw values would be greedy on one task and uniform on another.
DEFAULT_INVERSE_TEMPERATURE = 10.0
LEARNERS = ("fresh", "prior")


def prior_probability(
    q_prior: th.Tensor, q_learner: th.Tensor, inverse_temperature: float, normalize: bool = True
) -> th.Tensor:
    """
    The probability of executing the prior's proposal: a softmax over the two proposals' values, i.e. the sigmoid
    of ``inverse_temperature`` times their difference.

    :param q_prior: The critic's value of the prior's action in each state, shape ``[B]``.
    :param q_learner: The critic's value of the learner's action in each state, shape ``[B]``.
    :param inverse_temperature: How sharply the higher value wins (0: a fair coin; ``inf``: always the higher).
    :param normalize: Divide the difference by the mean magnitude of the two values (plus 1, so that values near 0
        do not make the choice greedy), which makes the choice independent of the scale of the task's rewards.
    :return: The probabilities, shape ``[B]``.
    """
    difference = q_prior - q_learner
    if normalize:
        difference = difference / (0.5 * (q_prior.abs() + q_learner.abs()) + 1.0)
    return th.sigmoid(inverse_temperature * difference)


class ExpansionPolicy(SACPolicy):
    """
    SAC's policy with a frozen ``prior`` actor of the same architecture beside its own (the learner). ``predict``
    executes the action of one of the two in each state, as the critic decides (see :func:`prior_probability`):
    sampled when ``deterministic=False``, the higher-valued one when ``deterministic=True``. The prior is part of
    the policy's state dict, so the saved zip holds it and ``ExpansionSAC.load`` restores both actors.

    :param args: SACPolicy's arguments.
    :param inverse_temperature: See :func:`prior_probability`.
    :param normalize_q: See :func:`prior_probability`'s ``normalize``.
    :param kwargs: SACPolicy's keyword arguments.
    """

    def __init__(
        self,
        *args: Any,
        inverse_temperature: float = DEFAULT_INVERSE_TEMPERATURE,
        normalize_q: bool = True,
        **kwargs: Any,
    ) -> None:
        if not is_real(inverse_temperature) or not 0 <= inverse_temperature <= float("inf"):
            raise ValueError(f"inverse_temperature must be a number >= 0 (inf: greedy), got {inverse_temperature!r}.")
        if not isinstance(normalize_q, bool):
            raise TypeError(f"normalize_q must be True or False, got {normalize_q!r}.")
        self.inverse_temperature = float(inverse_temperature)
        self.normalize_q = normalize_q
        super().__init__(*args, **kwargs)
        # Built after SACPolicy's optimizers, so that none of them holds it.
        self.prior = self.make_actor().requires_grad_(False)
        self.prior_choices = 0
        self.choices = 0

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(inverse_temperature=self.inverse_temperature, normalize_q=self.normalize_q)
        return data

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.prior.set_training_mode(False)

    def choose_prior(self, observation: PyTorchObs, prior: th.Tensor, learner: th.Tensor, greedy: bool) -> th.Tensor:
        """
        :param observation: The states.
        :param prior: The prior's proposals in them.
        :param learner: The learner's proposals in them.
        :param greedy: Take the higher-valued proposal instead of sampling.
        :return: Whether the prior's proposal is executed, per state, shape ``[B]``.
        """
        q_prior = th.cat(self.critic(observation, prior), dim=1).min(dim=1).values
        q_learner = th.cat(self.critic(observation, learner), dim=1).min(dim=1).values
        if greedy:
            return q_prior > q_learner
        probability = prior_probability(q_prior, q_learner, self.inverse_temperature, self.normalize_q)
        return th.bernoulli(probability).bool()

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # The prior proposes its mean: its pre-trained exploration noise says nothing about the task.
        prior = self.prior(observation, deterministic=True)
        learner = self.actor(observation, deterministic=deterministic)
        chosen = self.choose_prior(observation, prior, learner, greedy=deterministic)
        if not deterministic:
            # Counted for the collected data only, not for evaluations.
            self.prior_choices += int(chosen.sum())
            self.choices += chosen.numel()
        return th.where(chosen.unsqueeze(1), prior, learner)


class MultiInputExpansionPolicy(ExpansionPolicy, MultiInputPolicy):
    """:class:`ExpansionPolicy` for Dict observations (SAC's ``MultiInputPolicy``)."""


class ExpansionSAC(AtomicSave, SAC):
    """
    SB3's SAC with policy expansion (:class:`ExpansionPolicy`): the pre-trained actor stays frozen beside SAC's
    actor and the critic chooses between their proposals in every state. SAC's updates are unchanged: the learner
    and the critic train on everything both actors collected. It logs ``rollout/prior_fraction``, the share of
    actions collected since the previous log that were the prior's. Save and load it as any SB3 model
    (``model.save(path)``, ``ExpansionSAC.load(path)``); ``predict(obs, deterministic=True)`` gives the arbitrated
    greedy action that evaluation measures. Once the prior is no longer chosen, the learner alone is an ordinary SAC
    actor: ``model.learner_as_sac()`` hands it over.

    :param policy: ``"MlpPolicy"`` or ``"MultiInputPolicy"`` (or an :class:`ExpansionPolicy` subclass).
    :param env: The downstream environment.
    :param pretrained: The SEMDICE model (or its zip) whose actor becomes the prior, or an APT or CIC one, or the
        actor read from one (:func:`~sb3_semdice.finetune.pretrained.load_pretrained`: CIC's with its skill fixed);
        ``None`` leaves the prior at its initialisation (for loading).
    :param learner: ``"fresh"`` (SAC's own initialisation, the default) or ``"prior"`` (a copy of the prior, which
        then learns).
    :param policy_warmup: Collect SAC's warm-up steps (``learning_starts``, no updates) with the arbitrated policy
        instead of uniform random actions, so that the first data hold the prior's behaviour.
    :param kwargs: SAC's keyword arguments (``policy_kwargs`` may set ``inverse_temperature`` and ``normalize_q``).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": ExpansionPolicy,
        "MultiInputPolicy": MultiInputExpansionPolicy,
    }
    policy: ExpansionPolicy

    def __init__(
        self,
        policy: str | type[ExpansionPolicy],
        env: GymEnv | str,
        pretrained: Pretrained | None = None,
        learner: str = "fresh",
        policy_warmup: bool = True,
        **kwargs: Any,
    ) -> None:
        if learner not in LEARNERS:
            raise ValueError(f"learner must be one of {', '.join(map(repr, LEARNERS))}, got {learner!r}.")
        if not isinstance(policy_warmup, bool):
            raise TypeError(f"policy_warmup must be True or False, got {policy_warmup!r}.")
        self.learner = learner
        self.policy_warmup = policy_warmup
        super().__init__(policy, env, **kwargs)
        if pretrained is not None:
            self.set_prior(pretrained)

    def set_prior(self, pretrained: Pretrained) -> None:
        """
        Make ``pretrained``'s actor the prior (and, with ``learner="prior"``, the learner's start).

        :param pretrained: The SEMDICE, APT or CIC model, its zip, or its actor; the actor must have this model's
            architecture (build the model with :func:`sb3_semdice.finetune.finetune_kwargs` of it).
        """
        source = load_pretrained(pretrained)
        state = source.actor.state_dict()
        try:
            self.policy.prior.load_state_dict(state)
        except RuntimeError as error:
            raise ValueError(
                "The pre-trained actor does not fit this model's actor: build the model with the networks of the "
                f"{source.method} model (sb3_semdice.finetune.finetune_kwargs). {error}"
            ) from None
        if self.learner == "prior":
            self.actor.load_state_dict(state)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "learner"]

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> Any:
        # SB3 acts uniformly at random before learning_starts; the updates still wait for it.
        return super()._sample_action(0 if self.policy_warmup else learning_starts, action_noise, n_envs)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        if self.policy.choices:
            self.logger.record("rollout/prior_fraction", self.policy.prior_choices / self.policy.choices)
            self.policy.prior_choices = self.policy.choices = 0

    def learner_as_sac(self, env: GymEnv | str | None = None) -> SAC:
        """
        :param env: The environment of the new model (default: this model's).
        :return: A plain SB3 SAC whose actor and critic are this model's learner and critic (the prior dropped), to
            save and load with ``SAC.save`` / ``SAC.load``.
        """
        kwargs = dict(self.policy_kwargs)
        kwargs.pop("inverse_temperature", None)
        kwargs.pop("normalize_q", None)
        env = env if env is not None else self.env
        if env is None:
            raise ValueError("This model has no environment (it was loaded without one): pass env=...")
        policy = "MultiInputPolicy" if isinstance(self.observation_space, spaces.Dict) else "MlpPolicy"
        sac = SAC(policy, env, policy_kwargs=kwargs, use_sde=self.use_sde, device=self.device)
        state = {key: value for key, value in self.policy.state_dict().items() if not key.startswith("prior.")}
        sac.policy.load_state_dict(state)
        return sac
