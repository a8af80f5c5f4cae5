"""
State entropy of a policy, measured the same way for every method.

Protocol of :func:`state_entropy`:

* **policy**: the model as trained, stochastic (``deterministic=False``); ``None`` or ``"random"``
  is the uniform random policy.
* **states**: every observation the policy acts on, s_0 ... s_{T-1}, in complete episodes started
  from ``reset()``: episodes are rolled out until at least ``n_states`` observations are collected,
  and if that overshoots, ``n_states`` of them are drawn uniformly without replacement, so every
  method is measured on exactly ``n_states`` states (the estimator's bias depends on the count).
  URLB episodes have 1000 steps, so the default 10 000 states are exactly 10 episodes.
* **units**: each observation dimension is divided by a fixed, method-independent per-domain
  scale: the standard deviation of that dimension under the uniform random policy, shipped in
  ``sb3_semdice/data/entropy_scales.json`` (``scripts/compute_entropy_scales.py`` makes it).
  Dividing dimension i by s_i shifts the true differential entropy by exactly -log s_i; the k-NN
  estimate, which works with distances, also changes with the scale beyond that shift (it decides
  which dimensions dominate the neighbour search: raw walker distances are mostly joint velocities),
  which is why the scale is fixed once per domain and the same for every method and run.
* **estimator**: Kozachenko-Leonenko with the k-th nearest neighbour, k = 12
  (:func:`~sb3_semdice.common.density.kozachenko_leonenko_entropy`).
* **seed**: ``seed`` seeds the first reset, the policy's action sampling (in a forked torch RNG, so
  the caller's random streams are left alone, held by one thread at a time, so that calls from
  several threads give the number of a serial call) and the subsampling: a fixed seed gives the same
  number.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import threading
from collections.abc import Sequence
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_semdice.baselines import RandomPolicy
from sb3_semdice.common.density import kozachenko_leonenko_entropy
from sb3_semdice.common.validation import is_int

DEFAULT_N_STATES = 10_000
DEFAULT_K = 12
SCALES_RESOURCE = "data/entropy_scales.json"

ScaleSpec = str | float | Sequence[float] | np.ndarray | None

# torch has one global random generator, which SB3's predict samples from: a seeded rollout forks it,
# and two threads that fork it at once would draw from each other's seeded stream.
_SEEDED_ROLLOUT = threading.Lock()


@functools.cache
def load_entropy_scales() -> dict[str, Any]:
    """
    :return: The shipped ``entropy_scales.json``: ``{"protocol": {...}, "domains": {domain: {"scale": [...], ...}}}``.
    """
    text = resources.files("sb3_semdice").joinpath(SCALES_RESOURCE).read_text()
    return json.loads(text)


def env_domain(env: gym.Env | str) -> str | None:
    """
    The domain of an environment, read from its id: ``urlb/walker-stand-v0``, ``urlb/walker-pretrain-v0``
    and ``dm_control/walker-walk-v0`` are all ``"walker"``.

    :param env: An environment (its ``spec.id`` is read) or an environment id.
    :return: The domain, or ``None`` if the id names none of the domains in the shipped scales.
    """
    env_id = env if isinstance(env, str) else getattr(env.spec, "id", None)
    if env_id is None:
        return None
    domains = "|".join(map(re.escape, load_entropy_scales()["domains"]))
    match = re.search(rf"(?:^|[/:])({domains})-", env_id)
    return match.group(1) if match else None


def resolve_scale(scale: ScaleSpec, env: gym.Env | str, obs_dim: int) -> np.ndarray:
    """
    The per-dimension scale that observations are divided by before the entropy estimate.

    :param scale: ``None``: the shipped scale of the environment's domain (see :func:`env_domain`);
        a domain name such as ``"walker"``: that domain's shipped scale; ``"none"``: no scaling;
        a positive float or a sequence of ``obs_dim`` positive floats: that scale.
    :param env: The environment (or its id) whose domain ``scale=None`` looks up.
    :param obs_dim: Size of the flattened observations.
    :return: The scale, shape [obs_dim].
    """
    scale = named_scale(scale, env)
    if isinstance(scale, str):
        if scale == "none":
            return np.ones(obs_dim)
        scale = load_entropy_scales()["domains"][scale]["scale"]
    values = np.asarray(scale, dtype=np.float64)
    if values.ndim == 0:
        values = np.full(obs_dim, float(values))
    if values.shape != (obs_dim,):
        raise ValueError(f"The scale has shape {values.shape}, the flattened observations have {obs_dim} dimensions.")
    if not np.all(values > 0):
        raise ValueError("Every entry of the scale must be > 0.")
    return values


def named_scale(scale: ScaleSpec, env: gym.Env | str) -> ScaleSpec:
    """
    The scale with ``None`` replaced by the environment's domain; refuses an environment without a
    shipped scale and an unknown name, before any rollout.

    :param scale: As for :func:`resolve_scale`.
    :param env: The environment (or its id) whose domain ``scale=None`` looks up.
    :return: A domain name, ``"none"``, or the numbers as given.
    """
    domains = load_entropy_scales()["domains"]
    if scale is None:
        domain = env_domain(env)
        if domain is None:
            env_id = env if isinstance(env, str) else getattr(env.spec, "id", None)
            raise ValueError(
                f"No shipped entropy scale for environment {env_id!r} (known domains: {', '.join(domains)}). "
                'Pass scale="none" for raw observation units, or a float / per-dimension sequence.'
            )
        return domain
    if isinstance(scale, str) and scale != "none" and scale not in domains:
        raise ValueError(f'Unknown scale {scale!r}: use None, "none", one of {", ".join(domains)}, or numbers.')
    return scale


def _check_sizes(n_states: Any, k: Any) -> None:
    """Refuse an estimator neighbour ``k`` or a state count that the estimate cannot use."""
    for name, value in (("n_states", n_states), ("k", k)):
        if not is_int(value):
            raise TypeError(f"{name} must be an int, got {value!r}.")
    if k < 1:
        raise ValueError(f"k must be >= 1 (the estimator's k-th nearest neighbour), got {k}.")
    if n_states <= k:
        raise ValueError(f"n_states={n_states} must exceed k={k}.")


def _check_distinct(states: np.ndarray, k: int) -> None:
    """Refuse more than ``k`` copies of one state: a k-th neighbour distance of 0 gives an entropy of -inf."""
    _, counts = np.unique(states, axis=0, return_counts=True)
    if counts.max() > k:
        raise ValueError(
            f"{counts.max()} of the {len(states)} states are one and the same, more than k={k}: the k-NN entropy "
            "estimate is then -inf. The policy or the environment repeats an observation exactly (a constant "
            "observation, an environment that does not move?); check them, or raise k."
        )


def _check_env(env: Any) -> None:
    """Refuse an environment the protocol cannot roll out."""
    if isinstance(env, VecEnv):
        raise TypeError(
            "Pass a gymnasium.Env or an environment id, not a VecEnv: the protocol measures raw observations "
            "of complete episodes, which VecEnv auto-resets and VecNormalize would change."
        )
    if not isinstance(env, (str, gym.Env)):
        raise TypeError(f"The environment must be a gymnasium.Env or an environment id, got {type(env).__name__}.")


def _make_env(env: gym.Env | str, env_kwargs: dict[str, Any] | None = None) -> gym.Env:
    _check_env(env)
    if isinstance(env, str):
        import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)

        return gym.make(env, **(env_kwargs or {}))
    return env


def collect_states(
    model: Any,
    env: gym.Env | str,
    n_states: int = DEFAULT_N_STATES,
    seed: int | None = 0,
    deterministic: bool = False,
) -> np.ndarray:
    """
    Roll out a policy and return the observations it acts on, as the protocol in this module's
    docstring describes.

    :param model: Anything with SB3's ``predict(obs, state, episode_start, deterministic)``
        (an SB3 model, a :class:`~sb3_semdice.baselines.RandomPolicy`), or ``None`` / ``"random"``
        for uniformly random actions.
    :param env: A gymnasium environment whose episodes end (a ``TimeLimit``), or its id.
    :param n_states: Number of states to return.
    :param seed: Seed of the first reset, the action sampling and the subsampling; ``None`` for unseeded.
    :param deterministic: Use the policy's deterministic action (the protocol uses ``False``).
    :return: Flattened observations, float64, shape [n_states, obs_dim].
    """
    if not is_int(n_states):
        raise TypeError(f"n_states must be an int, got {n_states!r}.")
    if n_states < 1:
        raise ValueError(f"n_states must be >= 1, got {n_states}.")
    if hasattr(model, "get_vec_normalize_env") and model.get_vec_normalize_env() is not None:
        raise ValueError(
            "The model was trained on VecNormalize-d observations, which its predict() expects; "
            "state_entropy feeds it raw observations of a gymnasium.Env. Train without VecNormalize."
        )
    is_random = model is None or (isinstance(model, str) and model == "random")
    if not (is_random or callable(getattr(model, "predict", None))):
        raise TypeError(f"model must be an SB3 model (anything with SB3's predict), None or 'random', got {model!r}.")
    owns_env = isinstance(env, str)
    env = _make_env(env)
    if is_random:
        model = RandomPolicy(env.action_space, seed=seed)
    device = th.device(getattr(model, "device", "cpu"))
    cuda_devices = [device.index or 0] if device.type == "cuda" else []
    seeded = seed is not None
    try:
        with (
            _SEEDED_ROLLOUT if seeded else contextlib.nullcontext(),
            th.random.fork_rng(devices=cuda_devices, enabled=seeded),
        ):
            if seeded:
                th.manual_seed(seed)
            states = _rollout(model, env, n_states, seed, deterministic)
    finally:
        if owns_env:
            env.close()
    if len(states) > n_states:
        keep = np.sort(np.random.default_rng(seed).choice(len(states), size=n_states, replace=False))
        states = states[keep]
    return states


def _rollout(model: Any, env: gym.Env, n_states: int, seed: int | None, deterministic: bool) -> np.ndarray:
    """Whole episodes until at least ``n_states`` observations s_0 ... s_{T-1} are collected."""
    states: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    recurrent_state, episode_start = None, np.ones((1,), dtype=bool)
    while True:
        states.append(np.asarray(spaces.flatten(env.observation_space, obs), dtype=np.float64))
        action, recurrent_state = model.predict(
            obs, state=recurrent_state, episode_start=episode_start, deterministic=deterministic
        )
        obs, _, terminated, truncated, _ = env.step(action)
        episode_start = np.array([terminated or truncated])
        if terminated or truncated:
            if len(states) >= n_states:
                return np.stack(states)
            obs, _ = env.reset()


def state_entropy(
    model: Any,
    env: gym.Env | str,
    n_states: int = DEFAULT_N_STATES,
    k: int = DEFAULT_K,
    scale: ScaleSpec = None,
    seed: int | None = 0,
    deterministic: bool = False,
) -> float:
    """
    Kozachenko-Leonenko estimate (nats) of the entropy of the states a policy visits, in the fixed
    per-domain units of the shipped scales; the protocol is in this module's docstring.

    ``state_entropy(model, "urlb/walker-pretrain-v0")`` is the benchmark's number for a trained model.

    :param model: An SB3 model (or anything with its ``predict``), or ``None`` / ``"random"`` for the
        uniform random policy.
    :param env: A gymnasium environment or its id (made and closed here).
    :param n_states: Number of states (default 10 000: ten 1000-step URLB episodes).
    :param k: The estimator's neighbour (default 12).
    :param scale: ``None`` (the environment's domain's shipped scale), a domain name, ``"none"``,
        or explicit per-dimension scales; see :func:`resolve_scale`.
    :param seed: Seed of the rollouts; a fixed seed gives a fixed number.
    :param deterministic: Evaluate the deterministic policy instead (not the protocol).
    :return: The entropy estimate.
    """
    _check_sizes(n_states, k)
    owns_env = isinstance(env, str)
    env = _make_env(env)
    try:
        named_scale(scale, env)
        states = collect_states(model, env, n_states=n_states, seed=seed, deterministic=deterministic)
        scaled = states / resolve_scale(scale, env, states.shape[1])
    finally:
        if owns_env:
            env.close()
    _check_distinct(scaled, k)
    return kozachenko_leonenko_entropy(th.from_numpy(scaled), k=k)


class EntropyEvalCallback(BaseCallback):
    """
    Log the state entropy of the policy being trained (:func:`state_entropy`) as ``eval/state_entropy``,
    every ``eval_freq`` environment steps, then dump the logger; like SB3's ``EvalCallback``, it can
    also keep the model of highest state entropy (``best_model.zip``) and every result
    (``evaluations.npz``, arrays ``timesteps`` and ``state_entropy``).

    Constructible from plain keywords, so that rl_zoo3 hyperparameters can name it::

        callback:
          - sb3_semdice.evaluation.EntropyEvalCallback:
              env_id: urlb/walker-pretrain-v0
              eval_freq: 100000

    :param eval_env: The evaluation environment or its id; ``None`` makes one from ``env_id``, or else
        from the training environment's id. Use a separate environment from the training one.
    :param eval_freq: Evaluate every this many environment steps (``model.num_timesteps``, so all
        parallel envs count), unlike ``EvalCallback``'s count of callback calls.
    :param n_states: States per evaluation.
    :param k: The estimator's neighbour.
    :param scale: The observation scale, see :func:`resolve_scale`.
    :param seed: Seed of every evaluation (the same each time, so successive evaluations differ by the
        policy only); ``None`` for unseeded.
    :param env_id: Id of the evaluation environment, when ``eval_env`` is not given.
    :param env_kwargs: Keyword arguments of ``gym.make`` for an environment made from an id.
    :param best_model_save_path: Folder to save ``best_model.zip`` in, at each new highest state
        entropy; ``None`` saves none.
    :param log_path: Folder to write ``evaluations.npz`` in after each evaluation; ``None`` writes none.
    :param verbose: 1 prints each evaluation.
    """

    def __init__(
        self,
        eval_env: gym.Env | str | None = None,
        eval_freq: int = 10_000,
        n_states: int = DEFAULT_N_STATES,
        k: int = DEFAULT_K,
        scale: ScaleSpec = None,
        seed: int | None = 0,
        env_id: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        best_model_save_path: str | None = None,
        log_path: str | None = None,
        verbose: int = 1,
    ):
        super().__init__(verbose=verbose)
        if eval_env is not None and env_id is not None:
            raise ValueError("Pass eval_env or env_id, not both.")
        if not (is_int(eval_freq) and eval_freq >= 1):
            raise ValueError(f"eval_freq must be an int >= 1, got {eval_freq!r}.")
        _check_sizes(n_states, k)
        self.eval_env_spec = eval_env if eval_env is not None else env_id
        if self.eval_env_spec is not None:
            # Now, not at the first evaluation eval_freq steps into training.
            _check_env(self.eval_env_spec)
            named_scale(scale, self.eval_env_spec)
        self.eval_freq = eval_freq
        self.n_states = n_states
        self.k = k
        self.scale = scale
        self.seed = seed
        self.env_kwargs = env_kwargs
        self.best_model_save_path = best_model_save_path
        self.log_path = log_path
        self.eval_env: gym.Env | None = None
        self._owns_env = False
        self._next_eval = eval_freq
        self.timesteps: list[int] = []
        self.entropies: list[float] = []

    def _init_callback(self) -> None:
        self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq
        if self.eval_env is not None:
            return
        spec = self.eval_env_spec
        if spec is None:
            spec = self.training_env.get_attr("spec", indices=[0])[0]
            if spec is None:
                raise ValueError("The training environment has no id: pass eval_env or env_id.")
            spec = spec.id
        self._owns_env = isinstance(spec, str)
        self.eval_env = _make_env(spec, self.env_kwargs) if isinstance(spec, str) else spec
        resolve_scale(self.scale, self.eval_env, spaces.flatdim(self.eval_env.observation_space))
        for folder in (self.best_model_save_path, self.log_path):
            if folder is not None:
                os.makedirs(folder, exist_ok=True)

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self._next_eval = (self.num_timesteps // self.eval_freq + 1) * self.eval_freq
            self.evaluate()
        return True

    def evaluate(self) -> float:
        """Measure, record and dump the state entropy now; also kept in ``timesteps`` / ``entropies``."""
        assert self.eval_env is not None
        entropy = state_entropy(
            self.model, self.eval_env, n_states=self.n_states, k=self.k, scale=self.scale, seed=self.seed
        )
        is_best = entropy > max(self.entropies, default=-np.inf)
        self.timesteps.append(self.num_timesteps)
        self.entropies.append(entropy)
        if self.log_path is not None:
            np.savez(
                os.path.join(self.log_path, "evaluations.npz"), timesteps=self.timesteps, state_entropy=self.entropies
            )
        if is_best and self.best_model_save_path is not None:
            self.model.save(os.path.join(self.best_model_save_path, "best_model"))
        if self.verbose >= 1:
            print(f"Eval num_timesteps={self.num_timesteps}, state entropy={entropy:.3f}")
        self.logger.record("eval/state_entropy", entropy)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)
        return entropy

    def _on_training_end(self) -> None:
        if self._owns_env and self.eval_env is not None:
            self.eval_env.close()
            self.eval_env = None
