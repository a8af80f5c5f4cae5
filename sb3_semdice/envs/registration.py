"""URLB domains and tasks as gymnasium ids, ``urlb/<domain>-<task>-v0``, on top of Shimmy."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym

# Imported from the submodule, not as gym.register: gymnasium 0.29 calls register_urlb_envs through its plugin entry
# point while `import gymnasium` is still running, before the package has its `register` attribute.
from gymnasium.envs.registration import register, registry

from sb3_semdice.envs.wrappers import RewardFreeWrapper, URLBWrapper

DOMAINS: tuple[str, ...] = ("walker", "quadruped", "jaco")
TASKS: dict[str, list[str]] = {
    "walker": ["stand", "walk", "run", "flip"],
    "quadruped": ["stand", "walk", "run", "jump"],
    "jaco": ["reach_top_left", "reach_top_right", "reach_bottom_left", "reach_bottom_right"],
}
# The task each domain is pre-trained on (its reward hidden); registered as ``urlb/<domain>-pretrain-v0``.
PRETRAIN_TASKS: dict[str, str] = {"walker": "stand", "quadruped": "walk", "jaco": "reach_top_left"}
PRETRAIN = "pretrain"

# dm-control's step counts: walker 25 s / 0.025 s, quadruped 20 s / 0.02 s, jaco 10 s / 0.04 s.
# Kept as literals so that registering does not import dm-control (which fixes the MUJOCO_GL backend
# at import); tests check that these equal the step at which the dm-control environment itself ends.
EPISODE_STEPS: dict[str, int] = {"walker": 1000, "quadruped": 1000, "jaco": 250}

# Tasks dm-control's suite ships; the others are built in this package.
_SUITE_TASKS = {("walker", "stand"), ("walker", "walk"), ("walker", "run"), ("quadruped", "walk"), ("quadruped", "run")}


def urlb_env_id(domain: str, task: str) -> str:
    """
    :param domain: one of ``DOMAINS``
    :param task: one of ``TASKS[domain]``, or ``"pretrain"`` for the domain's reward-free pre-training id
    :return: the gymnasium id of that task
    :raises ValueError: for an unknown domain or task, listing the valid ones
    """
    if domain not in TASKS:
        raise ValueError(f"Unknown URLB domain {domain!r}; valid domains: {', '.join(DOMAINS)}")
    if task != PRETRAIN and task not in TASKS[domain]:
        valid = ", ".join([*TASKS[domain], PRETRAIN])
        raise ValueError(f"Unknown URLB task {task!r} for domain {domain!r}; valid tasks: {valid}")
    return f"urlb/{domain}-{task}-v0"


def _load_dm_env(domain: str, task: str, seed: int | None) -> Any:
    # Imported here, not at module level, so `import sb3_semdice.envs` leaves MUJOCO_GL unread.
    if (domain, task) in _SUITE_TASKS:
        from dm_control import suite

        return suite.load(domain, task, task_kwargs={"random": seed})
    if domain == "walker":
        from sb3_semdice.envs import walker

        return walker.flip(random=seed)
    if domain == "quadruped":
        from sb3_semdice.envs import quadruped

        return {"stand": quadruped.stand, "jump": quadruped.jump}[task](random=seed)
    from sb3_semdice.envs import jaco

    return jaco.load(task, random_state=seed)


def make_env(
    domain: str,
    task: str,
    reward_free: bool = False,
    flatten: bool = True,
    seed: int | None = None,
    render_mode: str | None = None,
    render_kwargs: dict[str, Any] | None = None,
) -> gym.Env:
    """
    Gymnasium entry point of the ``urlb/...`` ids: the dm-control environment in Shimmy's
    ``DmControlCompatibilityV0``, then ``URLBWrapper`` (and ``RewardFreeWrapper`` for pre-training).
    The raw dm-control environment stays reachable as ``env.unwrapped`` (``env.unwrapped.physics``, ...).

    :param domain: one of ``DOMAINS``
    :param task: one of ``TASKS[domain]``
    :param reward_free: return 0.0 rewards and put the task reward in ``info["task_reward"]``
    :param flatten: flatten observations to a float32 vector (otherwise keep Shimmy's Dict)
    :param seed: seed of dm-control's random state, so that even an unseeded first ``reset()`` is reproducible
    :param render_mode: Shimmy render mode (``"rgb_array"``, ``"depth_array"``, ``"multi_camera"``, ``"human"``)
    :param render_kwargs: passed to dm-control's ``physics.render`` (``width``, ``height``, ``camera_id``)
    :return: the wrapped environment
    """
    urlb_env_id(domain, task)
    from shimmy.dm_control_compatibility import DmControlCompatibilityV0

    env: gym.Env = DmControlCompatibilityV0(
        _load_dm_env(domain, task, seed), render_mode=render_mode, render_kwargs=render_kwargs
    )
    env = URLBWrapper(env, flatten=flatten)
    if reward_free:
        env = RewardFreeWrapper(env)
    return env


def make_urlb_env(domain: str, task: str, seed: int | None = None, **kwargs: Any) -> gym.Env:
    """
    ``gym.make`` of a URLB task by domain and task name, with a clear error for unknown names.

    :param domain: one of ``DOMAINS``
    :param task: one of ``TASKS[domain]``, or ``"pretrain"``
    :param seed: seeds the environment's random state and its action space
    :param kwargs: passed to ``gym.make`` (e.g. ``render_mode``, ``flatten``, ``max_episode_steps``)
    :return: the environment
    """
    env = gym.make(urlb_env_id(domain, task), seed=seed, **kwargs)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def register_every_task(
    env_id: Callable[[str, str], str], entry_point: Callable[..., gym.Env], time_limit: bool = True
) -> None:
    """
    Register an id for every task and for each domain's reward-free pre-training, each once: both the plugin entry
    point and ``import sb3_semdice.envs`` run the registration, and a second run leaves the ids as they are instead of
    making gymnasium warn about overriding each.

    :param env_id: the id of a (domain, task), ``PRETRAIN`` among the tasks
    :param entry_point: makes the env from ``domain``, ``task`` and, for pre-training, ``reward_free=True``
    :param time_limit: give each id its domain's episode length (else the env ends its episodes itself)
    """
    for domain in DOMAINS:
        tasks: dict[str, dict[str, Any]] = {task: {"task": task} for task in TASKS[domain]}
        tasks[PRETRAIN] = {"task": PRETRAIN_TASKS[domain], "reward_free": True}
        for task, kwargs in tasks.items():
            if env_id(domain, task) not in registry:
                register(
                    env_id(domain, task),
                    entry_point=entry_point,  # type: ignore[arg-type]  # gymnasium types it as a keywords-only creator
                    max_episode_steps=EPISODE_STEPS[domain] if time_limit else None,
                    kwargs={"domain": domain, **kwargs},
                )


def register_urlb_envs() -> None:
    """Register every ``urlb/<domain>-<task>-v0`` id and each domain's ``urlb/<domain>-pretrain-v0``, once."""
    register_every_task(urlb_env_id, make_env)
