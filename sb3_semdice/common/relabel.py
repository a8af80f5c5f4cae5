"""
Relabel the transitions of a reward-free replay buffer with a downstream task's reward, for the data hand-off.

Every URLB task rewards a function of the physics state its step leaves: positions, velocities and sensors, no
control cost, and jaco's targets fixed per task. dm-control computes a step's reward once, after the physics
sub-steps, as ``task.get_reward(physics)``; so a transition stored with that state
(:class:`~sb3_semdice.common.buffers.PhysicsStateStore`) gets the task's reward exactly, by setting the state in the
task's own environment (its floor, its target) and asking the task. Any other environment relabels from the stored
observations and actions with a ``reward_fn``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from tqdm import tqdm

RewardFn = Callable[[Any, np.ndarray, Any], np.ndarray]


def held_transitions(buffer: ReplayBuffer | DictReplayBuffer) -> dict[str, Any]:
    """
    The transitions a buffer holds, oldest first, with the env dimension folded into the first.

    :param buffer: an SB3 replay buffer (array or Dict observations), or a subclass of one
    :return: ``observations``, ``next_observations`` (arrays, or dicts of arrays), ``actions``, ``rewards``, ``dones``,
        ``timeouts``, and ``next_physics_states`` (``None`` unless the buffer stored them), each of length
        ``size() * n_envs``
    :raises ValueError: for a buffer with ``optimize_memory_usage=True`` (it keeps no separate next observations)
    """
    if getattr(buffer, "optimize_memory_usage", False):
        raise ValueError(
            "This buffer was built with optimize_memory_usage=True, which keeps no next observations of its own: "
            "collect the pre-training data with optimize_memory_usage=False to hand it on."
        )
    rows = np.arange(buffer.size())
    if buffer.full:
        rows = (rows + buffer.pos) % buffer.buffer_size

    def gather(array: np.ndarray) -> np.ndarray:
        return array[rows].reshape(len(rows) * buffer.n_envs, *array.shape[2:])

    def gather_observations(observations: Any) -> Any:
        if isinstance(observations, dict):
            return {key: gather(value) for key, value in observations.items()}
        return gather(observations)

    states = getattr(buffer, "next_physics_states", None)
    return {
        "observations": gather_observations(buffer.observations),
        "next_observations": gather_observations(buffer.next_observations),
        "actions": gather(buffer.actions),
        "rewards": gather(buffer.rewards),
        "dones": gather(buffer.dones),
        "timeouts": gather(buffer.timeouts),
        "next_physics_states": None if states is None else gather(states),
    }


def urlb_task_rewards(task: str, physics_states: np.ndarray, progress_bar: bool = False) -> np.ndarray:
    """
    The rewards a URLB task pays for steps that left the given physics states.

    :param task: the task's gymnasium id, e.g. ``"urlb/walker-walk-v0"`` (a pre-training id relabels for the task
        whose reward its pre-training hides)
    :param physics_states: ``[N, state_size]`` states (``physics.get_state()``: qpos, qvel, act)
    :param progress_bar: show a progress bar
    :return: the ``[N]`` float32 rewards, as ``env.step`` returns them
    :raises ValueError: for a task that is no URLB id, or states of another domain's size
    """
    env = gym.make(task)
    try:
        shimmy_env = env.unwrapped
        dm_env = getattr(shimmy_env, "_env", None)
        if dm_env is None or not hasattr(dm_env, "task"):
            raise ValueError(
                f"{task} is not a dm-control environment: pass a URLB task id (e.g. urlb/walker-walk-v0), or relabel "
                "with reward_fn=..."
            )
        # A reset places what the task fixes per episode outside the state (jaco's target site).
        env.reset(seed=0)
        physics = dm_env.physics
        state_size = physics.get_state().shape[0]
        if physics_states.ndim != 2 or physics_states.shape[1] != state_size:
            raise ValueError(
                f"The stored physics states have shape {physics_states.shape}; {task}'s physics has {state_size} "
                "entries per state: relabel a buffer of this task's domain."
            )
        rewards = np.empty(len(physics_states), dtype=np.float32)
        for index, state in enumerate(tqdm(physics_states, desc=f"relabel {task}", disable=not progress_bar)):
            # reset_context runs mj_forward on exit, which recomputes the sensors and sites the rewards read.
            with physics.reset_context():
                physics.set_state(state)
            rewards[index] = dm_env.task.get_reward(physics)
    finally:
        env.close()
    return rewards


def relabel(
    buffer: ReplayBuffer | DictReplayBuffer,
    task: str | None = None,
    reward_fn: RewardFn | None = None,
    device: str = "auto",
    progress_bar: bool = False,
) -> ReplayBuffer | DictReplayBuffer:
    """
    A copy of a buffer's transitions with a downstream task's rewards: SB3's own ``ReplayBuffer`` (or
    ``DictReplayBuffer``), one env wide, holding exactly those transitions, oldest first.

    Exactly one of ``task`` and ``reward_fn``:

    - ``task``, a URLB id: the reward of each transition is the task's reward of the physics state its step left,
      which the buffer must have stored (``replay_buffer_kwargs=dict(store_physics_states=True)`` in pre-training).
      Exact: it equals what ``env.step`` of the task returns for that step.
    - ``reward_fn(observations, actions, next_observations)``, for any environment: it gets every transition's
      arrays at once (``[N, ...]``, dicts of them for Dict observations) and returns ``[N]`` rewards.

    Dones and time-limit truncations are kept as they were collected.

    :param buffer: the pre-training's replay buffer (SEMDICE's, APT's, CIC's, or any SB3 buffer)
    :param task: a URLB task id, e.g. ``"urlb/walker-walk-v0"``
    :param reward_fn: the reward of a batch of transitions
    :param device: the new buffer's torch device
    :param progress_bar: show a progress bar while relabelling from physics states
    :return: the relabelled buffer
    :raises ValueError: for both or neither of ``task`` and ``reward_fn``, a ``task`` for a buffer that stored no
        physics states, an empty buffer, or rewards of the wrong shape
    """
    if (task is None) == (reward_fn is None):
        raise ValueError(
            "Pass exactly one of task= (a URLB id) and reward_fn=(observations, actions, next_observations)."
        )
    data = held_transitions(buffer)
    count = len(data["actions"])
    if count == 0:
        raise ValueError("The buffer holds no transitions to relabel.")
    if task is not None:
        if data["next_physics_states"] is None:
            raise ValueError(
                f"Relabelling for {task} needs the physics state of every transition, which this buffer did not "
                "store: pre-train with replay_buffer_kwargs=dict(store_physics_states=True), or pass reward_fn=..."
            )
        rewards = urlb_task_rewards(task, data["next_physics_states"], progress_bar)
    else:
        assert reward_fn is not None
        rewards = np.asarray(reward_fn(data["observations"], data["actions"], data["next_observations"]))
        if rewards.shape not in ((count,), (count, 1)):
            raise ValueError(f"reward_fn returned rewards of shape {rewards.shape}; expected ({count},), one each.")
    settings: dict[str, Any] = {
        "device": device,
        "n_envs": 1,
        "handle_timeout_termination": buffer.handle_timeout_termination,
    }
    relabelled: ReplayBuffer | DictReplayBuffer
    if isinstance(buffer, DictReplayBuffer):
        assert isinstance(buffer.observation_space, spaces.Dict)
        relabelled = DictReplayBuffer(count, buffer.observation_space, buffer.action_space, **settings)
    else:
        relabelled = ReplayBuffer(count, buffer.observation_space, buffer.action_space, **settings)
    _fill(relabelled, data, rewards.reshape(count).astype(np.float32))
    return relabelled


def _fill(target: ReplayBuffer | DictReplayBuffer, data: dict[str, Any], rewards: np.ndarray) -> None:
    """Write the transitions into an empty, one-env buffer of exactly their number, as a full buffer."""

    def write(stored: Any, new: Any) -> None:
        if isinstance(stored, dict):
            for key in stored:
                stored[key][:, 0] = new[key]
        else:
            stored[:, 0] = new

    write(target.observations, data["observations"])
    write(target.next_observations, data["next_observations"])
    target.actions[:, 0] = data["actions"]
    target.rewards[:, 0] = rewards
    target.dones[:, 0] = data["dones"]
    target.timeouts[:, 0] = data["timeouts"]
    target.pos, target.full = 0, True
