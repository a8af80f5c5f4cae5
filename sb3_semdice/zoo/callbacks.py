"""Callbacks that make rl_zoo3 measure SEMDICE by the state entropy of its policy instead of the episode reward."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import optuna
from rl_zoo3.callbacks import TrialEvalCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_semdice.evaluation import env_domain, state_entropy

# States per evaluation episode when the environment's spec has no time limit.
DEFAULT_EPISODE_STEPS = 1000


def single_env(vec_env: VecEnv) -> gym.Env | str:
    """
    The environment to measure the state entropy on, from an rl_zoo3 evaluation VecEnv:
    its first environment (with the ``env_wrapper`` of the hyperparameters) for a DummyVecEnv,
    otherwise its id. VecEnv wrappers such as VecNormalize are bypassed, as the protocol
    measures raw observations.

    :param vec_env: the evaluation environment rl_zoo3 made
    :return: a gymnasium environment, or an environment id
    """
    base = vec_env.unwrapped
    if isinstance(base, DummyVecEnv):
        return base.envs[0]
    return base.get_attr("spec", indices=[0])[0].id


def entropy_scale(env: gym.Env | str) -> str | None:
    """
    :param env: the environment measured
    :return: ``None`` (the shipped per-domain scale) for a URLB domain, else ``"none"`` (raw units)
    """
    return None if env_domain(env) is not None else "none"


def states_per_evaluation(env: gym.Env | str, n_episodes: int) -> int:
    """
    :param env: the environment measured
    :param n_episodes: rl_zoo3's ``--eval-episodes``
    :return: how many states one evaluation collects: ``n_episodes`` episodes of the time limit
    """
    spec = gym.spec(env) if isinstance(env, str) else env.spec
    episode_steps = spec.max_episode_steps if spec is not None and spec.max_episode_steps else DEFAULT_EPISODE_STEPS
    return n_episodes * episode_steps


class EntropyTrialEvalCallback(TrialEvalCallback):
    """
    rl_zoo3's trial evaluation, with the state entropy of the policy as the objective: every
    ``eval_freq`` calls it measures :func:`~sb3_semdice.evaluation.state_entropy` (stochastic
    policy, ``n_eval_episodes`` episodes' worth of states, fixed seed, shipped per-domain scale or
    raw units outside URLB), reports it to the optuna trial, which may prune the trial, and keeps
    it as ``last_mean_reward``, the value rl_zoo3's ``objective`` returns. No reward is read.

    Same constructor as ``TrialEvalCallback``; ``deterministic`` is ignored (the protocol
    measures the stochastic policy).
    """

    def __init__(
        self,
        eval_env: VecEnv,
        trial: optuna.Trial,
        n_eval_episodes: int = 5,
        eval_freq: int = 10000,
        deterministic: bool = True,
        verbose: int = 0,
        best_model_save_path: str | None = None,
        log_path: str | None = None,
    ) -> None:
        super().__init__(
            eval_env,
            trial,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            deterministic=deterministic,
            verbose=verbose,
            best_model_save_path=best_model_save_path,
            log_path=log_path,
        )
        self.entropy_env = single_env(self.eval_env)
        self.n_states = states_per_evaluation(self.entropy_env, n_eval_episodes)
        self.scale = entropy_scale(self.entropy_env)
        trial.set_user_attr("objective", "state_entropy")

    def _on_step(self) -> bool:
        if self.eval_freq <= 0 or self.n_calls % self.eval_freq != 0:
            return True
        entropy = state_entropy(self.model, self.entropy_env, n_states=self.n_states, scale=self.scale)
        self.last_mean_reward = entropy
        self.eval_idx += 1
        self.logger.record("eval/state_entropy", entropy)
        self._save(entropy)
        self.trial.report(entropy, self.eval_idx)
        if self.trial.should_prune():
            self.is_pruned = True
            return False
        return True

    def _save(self, entropy: float) -> None:
        """With ``--optimization-log-path``: keep the entropies and the trial's best model."""
        self.evaluations_timesteps.append(self.num_timesteps)
        # One entropy per evaluation, where SB3's EvalCallback (and its type) keeps a list of episode rewards.
        self.evaluations_results.append(entropy)  # type: ignore[arg-type]
        if self.log_path is not None:
            np.savez(self.log_path, timesteps=self.evaluations_timesteps, state_entropy=self.evaluations_results)
        if entropy > self.best_mean_reward:
            self.best_mean_reward = entropy
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
