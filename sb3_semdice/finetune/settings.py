"""
The settings of a hand-off that say how a fine-tuned SAC/TD3 model starts: :class:`WarmStart` (how the pre-trained
actor is kept through the first updates) and :class:`PriorData` (how the pre-training's relabelled data is used).
Both are frozen dataclasses, so that a study can record them (``dataclasses.asdict``) beside its runs.
"""

from __future__ import annotations

from dataclasses import dataclass

from sb3_semdice.common.validation import is_int, is_real

ANCHORS = ("mean", "kl")


@dataclass(frozen=True)
class WarmStart:
    """
    How a SAC/TD3 model fine-tuned from SEMDICE starts, so that its first updates keep what pre-training learned
    instead of replacing the pre-trained actor with what a fresh critic's first noisy gradients say.
    The defaults were chosen on tuning seed 100, apart from the fine-tuning study's reported seeds: the anchor's
    weight and decay by ``scripts/tune_warm_start.py``, which elements are on by the ablation block of
    ``scripts/finetune_study.py`` (docs/benchmarks/finetune.rst, "How the warm start's defaults were chosen"), and
    the anchor off by the choice of the default hand-off (docs/benchmarks/handoff.rst): on walker it keeps a little
    more of what pre-training learned, on quadruped it keeps an actor that is wrong for the task.

    :param policy_warmup: collect the first ``learning_starts`` env steps (SB3's warm-up, with no updates)
        with the pre-trained policy instead of SB3's uniform random actions: SAC samples its actor,
        TD3/DDPG take the actor's mean plus the configured action noise
    :param critic_warmup_steps: the first this many gradient steps update the critic only; the actor
        and SAC's entropy coefficient stay exactly as they were
    :param match_exploration: when the updates start, measure the pre-trained actor on replay states and
        explore as it does: SAC's target entropy becomes its entropy (SB3's default: -dim(A)) and the
        entropy coefficient starts at ``initial_ent_coef`` (SB3's default: 1.0); TD3/DDPG's action noise
        becomes Gaussian with its per-dimension std of the squashed actions
    :param initial_ent_coef: SAC's entropy coefficient when the updates start (with ``match_exploration``).
        The coefficient weighs entropy against the task's reward, which the pre-trained actor says nothing
        of, so it is a setting rather than a measurement; small, as dm-control rewards are at most 1 a step
    :param anchor: a penalty on the actor for moving away from the pre-trained actor on replay states:
        ``"mean"`` (squared distance of the squashed means), ``"kl"`` (SAC only: KL(pre-trained || actor)
        of the Gaussians, which tanh leaves unchanged) or ``None`` (the default)
    :param anchor_weight: the penalty's weight at the first actor update after the critic warm-up
    :param q_filter: apply the anchor only on the replay states where the critic values the pre-trained actor's
        deterministic action above the actor's own (the minimum over the critic's Q-networks; Nair et al., 2018's
        Q-filter), so that it holds the actor where the task's critic agrees with the pre-trained one and lets go
        where it does not. Logs the fraction of anchored states as ``train/anchor_kept_fraction``
    :param anchor_steps: the weight decays linearly to 0 over this many actor updates; by default more than the
        fine-tuning study's 6 000 actor updates, as the pre-trained walker forgot once the weight reached 0
    :param actor_lr_ramp_steps: the actor's learning rate rises linearly from 1 / this to its full value
        over this many actor updates after the critic warm-up (0: no ramp)
    :param trial_starts: before any update, the pre-trained actor and the model's own fresh actor each act
        deterministically from this many start states of the downstream task, the same ones for both, and the task's
        rewards decide: the pre-trained actor is kept (and warm-started) if its mean return is at least the fresh
        one's, else the model drops it and goes on as the algorithm from scratch (its own initial actor, settings
        and updates). The trial's steps count toward ``learn``'s total, its transitions are the first replay data,
        and the updates wait for its end (0: no trial; the warm start keeps the pre-trained actor)
    :param trial_steps: the steps of each try, fewer where the episode ends first
    """

    policy_warmup: bool = True
    critic_warmup_steps: int = 1000
    match_exploration: bool = True
    initial_ent_coef: float = 0.01
    anchor: str | None = None
    anchor_weight: float = 5.0
    q_filter: bool = False
    anchor_steps: int = 20_000
    actor_lr_ramp_steps: int = 0
    trial_starts: int = 0
    trial_steps: int = 125

    def __post_init__(self) -> None:
        for name in ("policy_warmup", "match_exploration", "q_filter"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"WarmStart {name} must be True or False, not {getattr(self, name)!r}.")
        for name in ("critic_warmup_steps", "anchor_steps", "actor_lr_ramp_steps", "trial_starts"):
            value = getattr(self, name)
            if not is_int(value) or value < 0:
                raise ValueError(f"WarmStart {name} must be an int >= 0, not {value!r}.")
        if self.anchor not in (*ANCHORS, None):
            raise ValueError(f"WarmStart anchor must be one of {', '.join(ANCHORS)} or None, not {self.anchor!r}.")
        if not is_real(self.anchor_weight) or not 0 <= self.anchor_weight < float("inf"):
            raise ValueError(f"WarmStart anchor_weight must be a finite number >= 0, not {self.anchor_weight!r}.")
        if self.anchor is not None and self.anchor_weight > 0 and self.anchor_steps == 0:
            raise ValueError("WarmStart anchor_steps must be > 0 with an anchor: the weight decays to 0 over them.")
        if self.q_filter and self.anchor is None:
            raise ValueError(
                "WarmStart q_filter decides where the anchor applies: set anchor='mean', or q_filter=False."
            )
        if not is_int(self.trial_steps) or self.trial_steps < 1:
            raise ValueError(f"WarmStart trial_steps must be an int >= 1, not {self.trial_steps!r}.")
        if not is_real(self.initial_ent_coef) or not 0 < self.initial_ent_coef < float("inf"):
            raise ValueError(f"WarmStart initial_ent_coef must be a finite number > 0, not {self.initial_ent_coef!r}.")

    def anchor_weight_at(self, actor_update: int) -> float:
        """
        :param actor_update: actor updates since the critic warm-up ended (0 for the first)
        :return: the anchor's weight at that update: ``anchor_weight`` decaying linearly to 0 at ``anchor_steps``
        """
        if self.anchor is None or self.anchor_steps == 0:
            return 0.0
        return self.anchor_weight * max(0.0, 1.0 - actor_update / self.anchor_steps)

    def actor_lr_scale_at(self, actor_update: int) -> float:
        """
        :param actor_update: actor updates since the critic warm-up ended (0 for the first)
        :return: the factor on the actor's learning rate at that update, from ``1 / actor_lr_ramp_steps`` up to 1
        """
        if self.actor_lr_ramp_steps == 0:
            return 1.0
        return min(1.0, (actor_update + 1) / self.actor_lr_ramp_steps)


@dataclass(frozen=True)
class PriorData:
    """
    How a fine-tuned SAC/TD3 model uses the pre-training's replay data, relabelled with the task's reward
    (:func:`~sb3_semdice.common.relabel.relabel`): beside its own transitions in every batch
    (:class:`~sb3_semdice.common.prior_buffer.PriorDataReplayBuffer`), and optionally for some updates on that
    data alone before the first env step.

    :param prior_fraction: the share of each batch drawn from the prior data (RLPD's symmetric sampling: 0.5), the
        rest from the model's own transitions; ``None`` draws uniformly from both together, as one buffer filled with
        the prior data would. Before the model has a transition of its own, batches are all prior data
    :param offline_updates: gradient steps on the prior data alone before the first env step (an offline warm-up;
        a warm start's critic-only steps count among them)
    """

    prior_fraction: float | None = 0.5
    offline_updates: int = 0

    def __post_init__(self) -> None:
        fraction = self.prior_fraction
        if fraction is not None and (not is_real(fraction) or not 0 <= fraction <= 1):
            raise ValueError(f"PriorData prior_fraction must be a number in [0, 1] or None, not {fraction!r}.")
        if not is_int(self.offline_updates) or self.offline_updates < 0:
            raise ValueError(f"PriorData offline_updates must be an int >= 0, not {self.offline_updates!r}.")
