"""
State entropy of a policy, measured the same way for every method.

Protocol of :func:`state_entropy`:

* **policy**: the model as trained, stochastic (``deterministic=False``); ``None`` or ``"random"``
  is the uniform random policy. A skill-conditioned model (CIC) acts under the skills that :class:`SkillPolicy`
  gives it: drawn as in its pre-training, or one fixed skill.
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
* **seed**: ``seed`` seeds the first reset, the policy's action sampling (in a forked torch RNG, held
  by one thread at a time, so that calls from several threads give the number of a serial call) and
  the subsampling: a fixed seed gives the same number. Seeded or not, the caller's random streams are
  left as they were: torch's, numpy's and Python's global ones, and the environment's action space
  (the random policy samples from a copy). Only the environment's own generator is reseeded, by the
  seeded first reset.
* **episode length**: an episode may have at most ``max_episode_steps`` steps: by default the
  environment's time limit (its ``TimeLimit`` wrapper or ``spec.max_episode_steps``), or, for an
  environment without one, ``DEFAULT_MAX_EPISODE_STEPS`` (100 000, a hundred URLB episodes). A longer
  episode is refused with an error, since the protocol needs complete episodes and an environment
  whose episodes never end would otherwise never return.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import random
import re
import threading
from collections.abc import Iterator, Sequence
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_semdice.baselines import CIC, RandomPolicy
from sb3_semdice.common.density import kozachenko_leonenko_entropy
from sb3_semdice.common.files import atomic_path
from sb3_semdice.common.relabel import held_transitions
from sb3_semdice.common.spaces import check_same_spaces, same_or_transposed
from sb3_semdice.common.validation import is_int

DEFAULT_N_STATES = 10_000
DEFAULT_K = 12
# The longest episode of an environment without a time limit: generous (a hundred 1000-step URLB episodes), so that
# only an environment whose episodes never end reaches it.
DEFAULT_MAX_EPISODE_STEPS = 100_000
SCALES_RESOURCE = "data/entropy_scales.json"

ScaleSpec = str | float | Sequence[float] | np.ndarray | None

# torch has one global random generator, which SB3's predict samples from: a rollout forks it, and two threads
# that fork it at once would draw from each other's stream and restore each other's state.
_ROLLOUT = threading.Lock()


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
    named = named_scale(scale, env)
    if named is None:  # named_scale keeps None only when it is given no env
        raise ValueError("scale=None needs the environment whose domain names the scale.")
    if isinstance(named, str):
        if named == "none":
            return np.ones(obs_dim)
        named = load_entropy_scales()["domains"][named]["scale"]
    values = scale_values(named)
    if values.ndim == 0:
        values = np.full(obs_dim, float(values))
    if values.shape != (obs_dim,):
        raise ValueError(f"The scale has shape {values.shape}, the flattened observations have {obs_dim} dimensions.")
    return values


def scale_values(scale: float | Sequence[float] | np.ndarray) -> np.ndarray:
    """
    :param scale: A positive float or a sequence of positive floats.
    :return: The scale as float64 numbers, of zero or one dimension.
    """
    try:
        values = np.asarray(scale, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise TypeError(
            f'scale must be None, "none", a domain name, a positive float or a sequence of them, got {scale!r}.'
        ) from error
    if values.ndim > 1:
        raise ValueError(f"scale must be one number or one per observation dimension, got shape {values.shape}.")
    if not np.all(np.isfinite(values) & (values > 0)):
        raise ValueError(f"Every entry of the scale must be > 0 and finite, got {scale!r}.")
    return values


def named_scale(scale: ScaleSpec, env: gym.Env | str | None) -> ScaleSpec:
    """
    The scale with ``None`` replaced by the environment's domain; refuses an environment without a
    shipped scale, an unknown name and numbers that are no scale, before any rollout.

    :param scale: As for :func:`resolve_scale`.
    :param env: The environment (or its id) whose domain ``scale=None`` looks up; ``None`` where it is not known
        yet, which leaves ``scale=None`` as it is.
    :return: A domain name, ``"none"``, or the numbers as given.
    """
    domains = load_entropy_scales()["domains"]
    if scale is None:
        if env is None:
            return None
        domain = env_domain(env)
        if domain is None:
            env_id = env if isinstance(env, str) else getattr(env.spec, "id", None)
            raise ValueError(
                f"No shipped entropy scale for environment {env_id!r} (known domains: {', '.join(domains)}). "
                'Pass scale="none" for raw observation units, or a float / per-dimension sequence.'
            )
        return domain
    if not isinstance(scale, str):
        scale_values(scale)
    elif scale != "none" and scale not in domains:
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


def env_name(env: gym.Env) -> str:
    """:return: What messages call an environment: its id, or else its class."""
    return env.spec.id if env.spec is not None else type(env.unwrapped).__name__


def time_limit(env: gym.Env) -> int | None:
    """:return: The environment's time limit: its ``TimeLimit`` wrapper's, else its ``spec.max_episode_steps``."""
    wrapped: gym.Env = env
    while isinstance(wrapped, gym.Wrapper):
        if isinstance(wrapped, gym.wrappers.TimeLimit):
            return wrapped._max_episode_steps
        wrapped = wrapped.env
    return None if env.spec is None else env.spec.max_episode_steps


def _check_max_episode_steps(max_episode_steps: Any) -> None:
    """Refuse a bound on the episode length that is neither ``None`` nor a positive int."""
    if not (max_episode_steps is None or (is_int(max_episode_steps) and max_episode_steps >= 1)):
        raise ValueError(f"max_episode_steps must be an int >= 1 or None, got {max_episode_steps!r}.")


def episode_bound(env: gym.Env, max_episode_steps: int | None) -> tuple[int, str]:
    """
    The most steps an episode of the rollout may have (see the protocol's episode length).

    :param env: The environment rolled out.
    :param max_episode_steps: The bound asked for, or ``None`` for the environment's time limit, else
        ``DEFAULT_MAX_EPISODE_STEPS``.
    :return: The bound, and where it comes from, for the message of an episode that exceeds it.
    """
    _check_max_episode_steps(max_episode_steps)
    if max_episode_steps is not None:
        return max_episode_steps, "max_episode_steps"
    limit = time_limit(env)
    if limit is not None:
        return limit, "the environment's time limit"
    return DEFAULT_MAX_EPISODE_STEPS, "DEFAULT_MAX_EPISODE_STEPS, for an environment without a time limit"


def _check_rollout_arguments(n_states: Any, seed: Any, deterministic: Any) -> None:
    """Refuse a state count, seed or ``deterministic`` flag of the wrong type or value."""
    if not is_int(n_states):
        raise TypeError(f"n_states must be an int, got {n_states!r}.")
    if n_states < 1:
        raise ValueError(f"n_states must be >= 1, got {n_states}.")
    if not (seed is None or is_int(seed)):
        raise TypeError(f"seed must be an int or None, got {seed!r}.")
    if not isinstance(deterministic, (bool, np.bool_)):
        raise TypeError(f"deterministic must be a bool, got {deterministic!r}.")


@contextlib.contextmanager
def _random_streams_kept(seed: int | None, cuda_devices: list[int]) -> Iterator[None]:
    """
    Roll out in a forked torch generator (seeded with ``seed``, or afresh) and leave numpy's and Python's global
    generators as they were, which a policy's ``predict`` or an environment may draw from; one thread at a time.
    """
    with _ROLLOUT, th.random.fork_rng(devices=cuda_devices):
        numpy_state, python_state = np.random.get_state(), random.getstate()
        if seed is None:
            th.seed()
        else:
            th.manual_seed(seed)
        try:
            yield
        finally:
            np.random.set_state(numpy_state)
            random.setstate(python_state)


def collect_states(
    model: Any,
    env: gym.Env | str,
    n_states: int = DEFAULT_N_STATES,
    seed: int | None = 0,
    deterministic: bool = False,
    max_episode_steps: int | None = None,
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
    :param max_episode_steps: The most steps an episode may have; ``None``: the environment's time limit, or
        ``DEFAULT_MAX_EPISODE_STEPS`` for an environment without one. A longer episode raises a ``RuntimeError``.
    :return: Flattened observations, float64, shape [n_states, obs_dim].
    """
    _check_rollout_arguments(n_states, seed, deterministic)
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
    try:
        bound = episode_bound(env, max_episode_steps)
        if hasattr(model, "observation_space") and hasattr(model, "action_space"):
            _check_spaces(env, model, "The environment")
        if is_random:
            model = RandomPolicy(env.action_space, seed=seed)
        device = th.device(getattr(model, "device", "cpu"))
        with _random_streams_kept(seed, [device.index or 0] if device.type == "cuda" else []):
            states = _rollout(model, env, n_states, seed, deterministic, bound)
    finally:
        if owns_env:
            env.close()
    if len(states) > n_states:
        keep = np.sort(np.random.default_rng(seed).choice(len(states), size=n_states, replace=False))
        states = states[keep]
    return states


def _rollout(
    model: Any, env: gym.Env, n_states: int, seed: int | None, deterministic: bool, bound: tuple[int, str]
) -> np.ndarray:
    """Whole episodes, of at most ``bound`` steps, until at least ``n_states`` observations s_0 ... s_{T-1}."""
    max_steps, source = bound
    states: list[np.ndarray] = []
    obs, _ = env.reset(seed=seed)
    recurrent_state, episode_start = None, np.ones((1,), dtype=bool)
    episode_steps = 0
    while True:
        states.append(np.asarray(spaces.flatten(env.observation_space, obs), dtype=np.float64))
        action, recurrent_state = model.predict(
            obs, state=recurrent_state, episode_start=episode_start, deterministic=deterministic
        )
        obs, _, terminated, truncated, _ = env.step(action)
        episode_steps += 1
        episode_start = np.array([terminated or truncated])
        if terminated or truncated:
            if len(states) >= n_states:
                return np.stack(states)
            obs, _ = env.reset()
            episode_steps = 0
        elif episode_steps >= max_steps:
            raise RuntimeError(
                f"An episode of {env_name(env)} has run {max_steps} steps without ending, the most it may have "
                f"({source}): the protocol measures complete episodes. Wrap the environment in "
                "gymnasium.wrappers.TimeLimit, or pass max_episode_steps the length of its longest episode."
            )


def state_entropy(
    model: Any,
    env: gym.Env | str,
    n_states: int = DEFAULT_N_STATES,
    k: int = DEFAULT_K,
    scale: ScaleSpec = None,
    seed: int | None = 0,
    deterministic: bool = False,
    max_episode_steps: int | None = None,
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
    :param max_episode_steps: The most steps an episode may have (see :func:`collect_states`).
    :return: The entropy estimate.
    """
    _check_sizes(n_states, k)
    owns_env = isinstance(env, str)
    env = _make_env(env)
    try:
        named_scale(scale, env)
        states = collect_states(
            model, env, n_states=n_states, seed=seed, deterministic=deterministic, max_episode_steps=max_episode_steps
        )
        scaled = states / resolve_scale(scale, env, states.shape[1])
    finally:
        if owns_env:
            env.close()
    _check_distinct(scaled, k)
    return kozachenko_leonenko_entropy(th.from_numpy(scaled), k=k)


def buffer_state_entropy(
    buffer: Any,
    env: gym.Env | str,
    n_states: int = DEFAULT_N_STATES,
    k: int = DEFAULT_K,
    scale: ScaleSpec = None,
    seed: int = 0,
) -> float:
    """
    The coverage of a replay buffer: the Kozachenko-Leonenko entropy (nats) of ``n_states`` of its next observations
    drawn uniformly without replacement, in the same units and with the same estimator as :func:`state_entropy`, so
    that a buffer's number and a policy's compare.

    :param buffer: an SB3 replay buffer of flat (``Box``) observations, e.g. a pre-training's
    :param env: the environment (or its id) whose domain's shipped scale applies (see :func:`resolve_scale`)
    :param n_states: states drawn (all the buffer holds, if fewer)
    :param k: the estimator's neighbour
    :param scale: as :func:`state_entropy`'s
    :param seed: seed of the draw
    :return: the entropy estimate
    :raises ValueError: for a Dict buffer, one with ``optimize_memory_usage=True`` (no next observations of its own),
        or one holding no more than ``k`` states
    """
    _check_sizes(n_states, k)
    if isinstance(buffer.next_observations, dict):
        raise ValueError("buffer_state_entropy measures flat observations, not a Dict buffer's.")
    # Flat observations, the env dimension folded: [transitions, observation size].
    states = held_transitions(buffer)["next_observations"].astype(np.float64)
    if len(states) <= k:
        raise ValueError(f"The buffer holds {len(states)} states, which k={k} neighbours need more than.")
    chosen = np.random.default_rng(seed).choice(len(states), size=min(n_states, len(states)), replace=False)
    owns_env = isinstance(env, str)
    made = _make_env(env)
    try:
        named_scale(scale, made)
        scaled = states[chosen] / resolve_scale(scale, made, states.shape[1])
    finally:
        if owns_env:
            made.close()
    _check_distinct(scaled, k)
    return kozachenko_leonenko_entropy(th.from_numpy(scaled), k=k)


class SkillPolicy:
    """
    A CIC model behind SB3's ``predict``, acting under the skills a measurement asks for: with ``skill=None`` as in
    its pre-training, a fresh skill z ~ U[0, 1]^skill_dim at each episode start and once a skill has lasted
    ``skill_update_freq`` steps; with a skill (the fine-tuning one, 0.5 in every dimension), under that one alone.
    ``state_entropy(SkillPolicy(cic), env)`` measures CIC as it behaves in pre-training.

    It acts for one environment, as the protocol's rollout steps it. The current skill and the steps taken under it
    are ``predict``'s recurrent state, which the rollout hands back at the next step; the skills are drawn from
    torch's generator, which :func:`collect_states` seeds with its ``seed``, so a seeded measurement draws the same
    skills every time and leaves the caller's generators as they were.

    :param model: The CIC model.
    :param skill: ``None`` for the skills of pre-training, or the skill to fix: one float for every dimension, or an
        array of shape [skill_dim].
    """

    def __init__(self, model: CIC, skill: float | np.ndarray | None = None):
        if not isinstance(model, CIC):
            raise TypeError(f"SkillPolicy acts for a CIC model, not {type(model).__name__}: measure that one directly.")
        self.model = model
        self.skill = None if skill is None else np.broadcast_to(np.asarray(skill, dtype=np.float32), model.skill_dim)

    @property
    def observation_space(self) -> spaces.Space:
        return self.model.observation_space

    @property
    def action_space(self) -> spaces.Space:
        return self.model.action_space

    @property
    def device(self) -> th.device:
        return self.model.device

    def get_vec_normalize_env(self) -> Any:
        return self.model.get_vec_normalize_env()

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        :param observation: One observation of the environment.
        :param state: The skill and the steps taken under it, as the previous call returned them (``None`` at first).
        :param episode_start: Whether ``observation`` starts an episode, shape [1].
        :param deterministic: Whether to return the deterministic action.
        :return: The action, and the skill it was taken under with the steps taken under it (``None`` for a fixed
            skill).
        """
        if self.skill is not None:
            return self.model.predict(observation, deterministic=deterministic, skill=self.skill)[0], None
        skill, steps = self._current_skill(state, episode_start)
        action, _ = self.model.predict(observation, deterministic=deterministic, skill=skill)
        return action, (skill, np.array([steps + 1]))

    def _current_skill(
        self, state: tuple[np.ndarray, ...] | None, episode_start: np.ndarray | None
    ) -> tuple[np.ndarray, int]:
        """:return: the skill to act under now and the steps already taken under it, 0 for a fresh one"""
        if state is not None and not (episode_start is not None and np.any(episode_start)):
            skill, steps = state
            if steps[0] < self.model.skill_update_freq:
                return skill, int(steps[0])
        return th.rand(self.model.skill_dim).numpy(), 0


def _check_callback_arguments(
    eval_env: Any,
    eval_freq: Any,
    seed: Any,
    env_id: Any,
    env_kwargs: Any,
    best_model_save_path: Any,
    log_path: Any,
) -> None:
    """Refuse an argument of :class:`EntropyEvalCallback` of the wrong type or value, naming it."""
    if eval_env is not None and env_id is not None:
        raise ValueError("Pass eval_env or env_id, not both.")
    if not (is_int(eval_freq) and eval_freq >= 1):
        raise ValueError(f"eval_freq must be an int >= 1, got {eval_freq!r}.")
    if not (seed is None or is_int(seed)):
        raise TypeError(f"seed must be an int or None, got {seed!r}.")
    if not (env_id is None or isinstance(env_id, str)):
        raise TypeError(f"env_id must be an environment id (a str) or None, got {env_id!r}.")
    if not (env_kwargs is None or isinstance(env_kwargs, dict)):
        raise TypeError(f"env_kwargs must be a dict of gym.make keywords or None, got {env_kwargs!r}.")
    if env_kwargs is not None and isinstance(eval_env, gym.Env):
        raise ValueError("env_kwargs are for an environment made from an id: make eval_env with them yourself.")
    for name, folder in (("best_model_save_path", best_model_save_path), ("log_path", log_path)):
        if not (folder is None or isinstance(folder, (str, os.PathLike))):
            raise TypeError(f"{name} must be a folder (a str or path) or None, got {folder!r}.")


def _check_spaces(eval_env: gym.Env, model: Any, role: str) -> None:
    """
    Refuse an evaluation environment whose spaces are not the model's: its policy could not act in it.

    :param role: What the environment is, for the message (e.g. ``"EntropyEvalCallback's evaluation environment"``).
    """
    check_same_spaces(
        "the model",
        (model.observation_space, model.action_space),
        "the environment",
        (eval_env.observation_space, eval_env.action_space),
        refused=f"{role} {env_name(eval_env)} does not fit the model",
        fix="Evaluate on an environment like the one the model trains on.",
        same=same_or_transposed,
    )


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
    :param max_episode_steps: The most steps an episode of the evaluation may have (see :func:`collect_states`).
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
        max_episode_steps: int | None = None,
    ):
        if not is_int(verbose):
            raise TypeError(f"verbose must be an int, got {verbose!r}.")
        super().__init__(verbose=verbose)
        # Every argument now, not at the first evaluation eval_freq steps into training.
        _check_callback_arguments(eval_env, eval_freq, seed, env_id, env_kwargs, best_model_save_path, log_path)
        _check_sizes(n_states, k)
        _check_max_episode_steps(max_episode_steps)
        self.eval_env_spec = eval_env if eval_env is not None else env_id
        if self.eval_env_spec is not None:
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
        self.max_episode_steps = max_episode_steps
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
        _check_spaces(self.eval_env, self.model, "EntropyEvalCallback's evaluation environment")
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
            self.model,
            self.eval_env,
            n_states=self.n_states,
            k=self.k,
            scale=self.scale,
            seed=self.seed,
            max_episode_steps=self.max_episode_steps,
        )
        is_best = entropy > max(self.entropies, default=-np.inf)
        self.timesteps.append(self.num_timesteps)
        self.entropies.append(entropy)
        # Through a temporary file: an interrupted write leaves the previous results and best model whole.
        if self.log_path is not None:
            with atomic_path(os.path.join(self.log_path, "evaluations.npz"), suffix=".npz") as temporary:
                np.savez(temporary, timesteps=self.timesteps, state_entropy=self.entropies)
        if is_best and self.best_model_save_path is not None:
            with atomic_path(os.path.join(self.best_model_save_path, "best_model.zip"), suffix=".zip") as temporary:
                self.model.save(temporary)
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
