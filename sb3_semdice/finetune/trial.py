"""
The trial of a warm start (:class:`~sb3_semdice.finetune.warm_start.WarmStart`'s ``trial_starts``): the pre-trained
actor and a fresh one each act from the same start states of the downstream task, and its rewards decide which one
the fine-tuning keeps.

A pre-trained actor can be right or wrong for a downstream task, and only the task's rewards can tell which. A
critic cannot tell yet at the start: it has seen nothing of the task, and once trained, its values compare single
actions followed by the actor it was trained for, not two actors. The trial measures the two actors directly, each
deterministic as an evaluation would run it. Both start from the same states (the environment reseeded alike for
each pair of tries), so that the comparison is paired: where returns depend as much on the start state as on the
actor (on URLB's quadruped a quarter of the start states are upright, and an actor that keeps still collects
almost every reward from them), unpaired tries would mostly compare start states.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.type_aliases import RolloutReturn
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

PRETRAINED, FRESH = 0, 1
ACTOR_NAMES = ("pretrained", "fresh")


def most_trial_steps(starts: int, steps: int, n_envs: int) -> int:
    """:return: the most env steps a trial takes (each env's step counted): two tries from each start state"""
    return 2 * starts * steps * n_envs


@dataclass
class ActorTrial:
    """
    The schedule and the results of one trial: for each start state, a try of the pre-trained actor, then one of the
    fresh actor from the same state; a try lasts ``steps`` steps, or until every environment's episode has ended.

    :param starts: start states per environment
    :param steps: steps per try
    :param seed: the environments are reseeded with ``seed + start * n_envs`` before both tries of a start
    :param n_envs: the environments stepping at once
    """

    starts: int
    steps: int
    seed: int
    n_envs: int
    returns: tuple[list[float], list[float]] = field(default_factory=lambda: ([], []))

    @property
    def decided(self) -> bool:
        """Whether both actors have had all their tries."""
        return all(len(returns) == self.starts * self.n_envs for returns in self.returns)

    @property
    def total_steps(self) -> int:
        """The most env steps the trial takes (each env's step counted)."""
        return most_trial_steps(self.starts, self.steps, self.n_envs)

    def start_seed(self, start: int) -> int:
        """:return: the seed that puts the environments into the start states of ``start``"""
        return self.seed + start * self.n_envs

    def add_try(self, actor: int, returns: np.ndarray) -> None:
        """Record one try of ``actor`` (``PRETRAINED`` or ``FRESH``): each environment's return."""
        self.returns[actor].extend(float(value) for value in returns)

    def mean_returns(self) -> dict[str, float]:
        """:return: each actor's mean return over its tries"""
        return {name: float(np.mean(self.returns[index])) for index, name in enumerate(ACTOR_NAMES)}

    def keeps_pretrained(self) -> bool:
        """:return: whether the pre-trained actor's mean return is at least the fresh actor's"""
        means = self.mean_returns()
        return means["pretrained"] >= means["fresh"]


class TrialMixin:
    """
    The trial's part of a warm-start model (:class:`~sb3_semdice.finetune.warm_start.WarmStartSAC` and the others):
    it runs as the first rollout of ``learn``, then keeps or drops the pre-trained actor. The model provides
    ``_fresh_actions`` (the fresh actor's deterministic actions) and ``_drop_pretrained``.
    """

    # Set by the warm-start model; declared for the type checker.
    warm_start: Any
    pretrained_actor: Any
    actor: Any
    policy: Any
    replay_buffer: Any
    logger: Any
    device: th.device
    _fresh_actor: Any
    trial_returns: dict[str, float] | None
    kept_pretrained: bool | None
    _vec_normalize_env: VecNormalize | None
    _last_obs: np.ndarray | dict[str, np.ndarray] | None
    _last_original_obs: np.ndarray | dict[str, np.ndarray] | None

    def _prepare_trial(self) -> None:
        """Keep the model's own initial actor, the one it would start from without SEMDICE, for the trial."""
        if self.optimize_memory_usage:  # type: ignore[attr-defined]
            raise ValueError(
                "The warm start's trial cuts its tries short, which a replay buffer with optimize_memory_usage=True "
                "cannot store: pass optimize_memory_usage=False, or WarmStart(trial_starts=0)."
            )
        # Built without drawing from torch's generator, so that the rest of the run draws what it would without it.
        with th.random.fork_rng(devices=[]):
            fresh = self.policy.make_actor()  # type: ignore[attr-defined]
        fresh.load_state_dict(self.actor.state_dict())
        self._fresh_actor = fresh.to(self.device).requires_grad_(False)

    def _setup_learn(self, total_timesteps: int, *args: Any, **kwargs: Any) -> tuple[int, BaseCallback]:
        total_timesteps, callback = super()._setup_learn(total_timesteps, *args, **kwargs)  # type: ignore[misc]
        if self.in_trial:
            assert self.warm_start is not None
            trial_steps = most_trial_steps(self.warm_start.trial_starts, self.warm_start.trial_steps, self.n_envs)  # type: ignore[attr-defined]
            steps = total_timesteps - self.num_timesteps  # type: ignore[attr-defined]
            if steps < trial_steps:
                raise ValueError(
                    f"learn's {steps} steps leave no room after the warm start's trial "
                    f"(up to {trial_steps} steps): learn for more, or pass smaller WarmStart trial_starts/trial_steps."
                )
            self._check_early_resets()
        return total_timesteps, callback

    def _check_early_resets(self) -> None:
        """Refuse, before any step, an env whose Monitor would refuse the trial's resets between its tries."""
        env: VecEnv = self.env  # type: ignore[attr-defined]
        monitored = [index for index, wrapped in enumerate(env.env_is_wrapped(Monitor)) if wrapped]
        if monitored and not all(env.get_attr("allow_early_resets", indices=monitored)):
            raise ValueError(
                "The warm start's trial resets the env between its tries, before an episode may have ended, which "
                "a Monitor(allow_early_resets=False) refuses: wrap the env with Monitor(env, allow_early_resets=True), "
                "or pass WarmStart(trial_starts=0)."
            )

    @property
    def in_trial(self) -> bool:
        """Whether the trial of the two actors is still to run (the updates wait for its end)."""
        return self._fresh_actor is not None

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback, *args: Any, **kwargs: Any) -> RolloutReturn:
        if self.in_trial:
            return self._run_trial(env, callback)
        return super().collect_rollouts(env, callback, *args, **kwargs)  # type: ignore[misc]

    def _run_trial(self, env: VecEnv, callback: BaseCallback) -> RolloutReturn:
        """
        Run the trial (:mod:`~sb3_semdice.finetune.trial`) as the first rollout: its steps are counted, stored and
        seen by the callbacks as SB3's own are; then keep or drop the pre-trained actor.
        """
        assert self.warm_start is not None
        seed = self.seed if self.seed is not None else int(np.random.randint(2**31 - 1))  # type: ignore[attr-defined]
        trial = ActorTrial(self.warm_start.trial_starts, self.warm_start.trial_steps, seed, env.num_envs)
        steps = 0
        for start in range(trial.starts):
            for actor in (PRETRAINED, FRESH):
                returns, taken, go_on = self._trial_try(env, callback, actor, trial.start_seed(start), trial.steps)
                steps += taken
                if not go_on:
                    return RolloutReturn(steps * env.num_envs, 0, continue_training=False)
                trial.add_try(actor, returns)
        self._end_trial(trial)
        # Ordinary collection goes on from start states that the trial did not use.
        self._reset_env(env, trial.start_seed(trial.starts))
        return RolloutReturn(steps * env.num_envs, 0, continue_training=True)

    def _trial_try(
        self, env: VecEnv, callback: BaseCallback, actor: int, seed: int, max_steps: int
    ) -> tuple[np.ndarray, int, bool]:
        """
        One try of ``actor`` (``PRETRAINED`` or ``FRESH``) from the start states of ``seed``: each env's return until
        its episode ends.

        :return: the returns, the steps taken, and whether the callbacks let training go on
        """
        self._reset_env(env, seed)
        returns = np.zeros(env.num_envs)
        running = np.ones(env.num_envs, dtype=bool)
        for step in range(1, max_steps + 1):
            observations = self.policy.obs_to_tensor(self._last_obs)[0]  # type: ignore[attr-defined]
            with th.no_grad():
                if actor == PRETRAINED:
                    scaled = self.pretrained_actor(observations, deterministic=True).cpu().numpy()  # type: ignore[misc]
                else:
                    scaled = self._fresh_actions(observations).cpu().numpy()
            new_obs, rewards, dones, infos = env.step(self.policy.unscale_action(scaled))  # type: ignore[attr-defined]
            self.num_timesteps += env.num_envs  # type: ignore[attr-defined]
            callback.update_locals(locals())
            if not callback.on_step():
                return returns, step, False
            # The task's own rewards decide, not VecNormalize's scaled ones.
            original = rewards if self._vec_normalize_env is None else self._vec_normalize_env.get_original_reward()
            returns += np.where(running, original, 0.0)
            self._update_info_buffer(infos, dones)  # type: ignore[attr-defined]
            self._store_transition(self.replay_buffer, scaled, new_obs, rewards, dones, infos)  # type: ignore[attr-defined]
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)  # type: ignore[attr-defined]
            running &= ~dones
            if not running.any():
                break
        return returns, step, True

    def _reset_env(self, env: VecEnv, seed: int) -> None:
        """Start new episodes in every env, from the start states of ``seed``."""
        env.seed(seed)
        self._last_obs = env.reset()  # type: ignore[assignment]
        if self._vec_normalize_env is not None:
            self._last_original_obs = self._vec_normalize_env.get_original_obs()

    def _end_trial(self, trial: ActorTrial) -> None:
        """Keep the pre-trained actor, or drop it and go on as the algorithm from scratch."""
        self.trial_returns = trial.mean_returns()
        self.kept_pretrained = trial.keeps_pretrained()
        if not self.kept_pretrained:
            self._drop_pretrained()
        self._fresh_actor = None
        for name, value in self.trial_returns.items():
            self.logger.record(f"train/trial_{name}_return", value)
        self.logger.record("train/kept_pretrained", int(self.kept_pretrained))
        if self.verbose >= 1:  # type: ignore[attr-defined]
            kept = "keeps the pre-trained actor" if self.kept_pretrained else "drops the pre-trained actor"
            returns = ", ".join(f"{name} {value:.1f}" for name, value in self.trial_returns.items())
            print(f"Warm start: the trial ({returns}) {kept}")

    def _fresh_actions(self, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """:return: the fresh actor's deterministic actions, squashed to [-1, 1]"""
        raise NotImplementedError

    def _drop_pretrained(self) -> None:
        """Become the algorithm from scratch."""
        raise NotImplementedError
