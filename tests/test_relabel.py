"""Exact relabelling of stored transitions with a URLB task's reward, checked against the task env's own steps."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_semdice import DICEReplayBuffer
from sb3_semdice.common.relabel import held_transitions, relabel, urlb_task_rewards
from sb3_semdice.envs import DOMAINS, PHYSICS_STATE_KEY, TASKS, urlb_env_id

ALL_TASKS = [(domain, task) for domain in DOMAINS for task in TASKS[domain]]
STEPS = 40


def _dm_env(env: gym.Env):
    """The dm-control environment under the URLB wrappers (its physics and task)."""
    return env.unwrapped._env


def _full_state(physics) -> np.ndarray:
    """Everything a step depends on (the solver's warm start included), so that a replayed step is the same step."""
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(physics.model.ptr, spec))
    mujoco.mj_getState(physics.model.ptr, physics.data.ptr, state, spec)
    return state


def _set_full_state(physics, state: np.ndarray) -> None:
    # reset_context runs mj_forward on exit, which recomputes the sensors and sites the rewards read.
    with physics.reset_context():
        mujoco.mj_setState(physics.model.ptr, physics.data.ptr, state, mujoco.mjtState.mjSTATE_INTEGRATION)


def _near_target(env: gym.Env, rng: np.random.Generator) -> None:
    """
    Put the jaco arm's hand near the task's target by a random search over its joint angles: random actions almost
    never reach it, and a relabelling that only ever sees reward 0 checks nothing.
    """
    dm_env = _dm_env(env)
    physics, task = dm_env.physics, dm_env.task

    def distance() -> float:
        hand = physics.bind(task._hand.tool_center_point).xpos
        return float(np.linalg.norm(hand - physics.bind(task._target).xpos))

    best_qpos, best = physics.data.qpos.copy(), distance()
    for scale in (1.0, 0.3, 0.1, 0.03):
        for _ in range(150):
            candidate = best_qpos + scale * rng.normal(size=best_qpos.shape)
            with physics.reset_context():
                physics.data.qpos[:] = candidate
            if (value := distance()) < best:
                best_qpos, best = candidate, value
    with physics.reset_context():
        physics.data.qpos[:] = best_qpos
        physics.data.qvel[:] = 0.0


def _collect(env_id: str, seed: int = 0, replayable: bool = False):
    """
    Random transitions of one env, through the buffer that pre-training uses: the buffer, the rewards ``env.step``
    returned, and for each step its full state before and its action.

    :param replayable: start every step from its state set anew (:func:`_set_full_state`), as a replay in another
        env starts. dm-control's default step (mj_step2, then mj_step1) carries quantities over from the step
        before, which a state does not hold: chaotic enough near jaco's joint limits that a replay from the bare
        state drifts.
    """
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    buffer = DICEReplayBuffer(STEPS, env.observation_space, env.action_space, device="cpu", store_physics_states=True)
    observation, _ = env.reset(seed=seed)
    rewards, starts, actions = [], [], []
    physics = _dm_env(env).physics
    for step in range(STEPS):
        if "jaco" in env_id and step % 10 == 0:
            _near_target(env, rng)
            # One unstored step, so that the next stored observation is of the state the arm is in now.
            observation = env.step(np.zeros(env.action_space.shape, dtype=np.float32))[0]
        action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        starts.append(_full_state(physics))
        if replayable:
            _set_full_state(physics, starts[-1])
        actions.append(action)
        next_observation, reward, terminated, truncated, info = env.step(action)
        buffer.add(observation[None], next_observation[None], action[None], np.array([reward]),
                   np.array([terminated]), [{**info, "TimeLimit.truncated": truncated}])  # fmt: skip
        rewards.append(reward)
        observation = next_observation
    env.close()
    return buffer, np.array(rewards, dtype=np.float32), starts, actions


@pytest.mark.parametrize(("domain", "task"), ALL_TASKS)
def test_relabelled_rewards_are_those_the_task_env_returned(domain, task):
    env_id = urlb_env_id(domain, task)
    buffer, rewards, _, _ = _collect(env_id)
    relabelled = relabel(buffer, task=env_id)
    np.testing.assert_allclose(relabelled.rewards[:, 0], rewards, atol=1e-6, rtol=0)
    # Not a check of zeros: every task's transitions here pay some reward.
    assert rewards.max() > 1e-3


@pytest.mark.parametrize("domain", DOMAINS)
def test_pretraining_states_relabel_as_each_task_env_steps_them(domain):
    """The pre-training env's physics (floor, no target) must be the task's: a task env replays its steps."""
    buffer, _, starts, actions = _collect(urlb_env_id(domain, "pretrain"), seed=1, replayable=True)
    states = held_transitions(buffer)["next_physics_states"]
    for task in TASKS[domain]:
        env_id = urlb_env_id(domain, task)
        relabelled = urlb_task_rewards(env_id, states)
        env = gym.make(env_id)
        env.reset(seed=0)
        physics = _dm_env(env).physics
        stepped = []
        for start, action in zip(starts, actions, strict=True):
            _set_full_state(physics, start)
            stepped.append(env.step(action)[1])
        env.close()
        np.testing.assert_allclose(relabelled, stepped, atol=1e-6, rtol=0, err_msg=env_id)


def test_the_relabelled_buffer_is_sb3s_own_holding_every_transition_oldest_first():
    buffer, rewards, _, _ = _collect(urlb_env_id("walker", "walk"))
    data = held_transitions(buffer)
    relabelled = relabel(buffer, task="urlb/walker-walk-v0")
    assert type(relabelled) is ReplayBuffer and relabelled.full and relabelled.n_envs == 1
    np.testing.assert_array_equal(relabelled.observations[:, 0], data["observations"])
    np.testing.assert_array_equal(relabelled.next_observations[:, 0], data["next_observations"])
    np.testing.assert_array_equal(relabelled.actions[:, 0], data["actions"])
    # A wrapped-around buffer gives its transitions oldest first.
    wrapped = DICEReplayBuffer(STEPS // 2, buffer.observation_space, buffer.action_space, store_physics_states=True)
    for index in range(STEPS):
        info = {PHYSICS_STATE_KEY: buffer.next_physics_states[index, 0]}
        wrapped.add(data["observations"][index][None], data["next_observations"][index][None],
                    data["actions"][index][None], np.zeros(1), np.zeros(1), [info])  # fmt: skip
    np.testing.assert_allclose(relabel(wrapped, task="urlb/walker-walk-v0").rewards[:, 0], rewards[STEPS // 2 :])


def test_a_reward_fn_relabels_any_buffer():
    buffer, _, _, _ = _collect(urlb_env_id("walker", "stand"))
    relabelled = relabel(buffer, reward_fn=lambda observations, actions, next_observations: actions.sum(axis=1))
    np.testing.assert_allclose(relabelled.rewards[:, 0], held_transitions(buffer)["actions"].sum(axis=1), rtol=1e-6)
    with pytest.raises(ValueError, match="one each"):
        relabel(buffer, reward_fn=lambda observations, actions, next_observations: np.zeros(3))


def test_relabelling_refuses_what_it_cannot_do_exactly():
    buffer, _, _, _ = _collect(urlb_env_id("walker", "stand"))
    with pytest.raises(ValueError, match="exactly one of"):
        relabel(buffer)
    with pytest.raises(ValueError, match="exactly one of"):
        relabel(buffer, task="urlb/walker-walk-v0", reward_fn=lambda *arrays: np.zeros(STEPS))
    plain = ReplayBuffer(10, buffer.observation_space, buffer.action_space)
    plain.add(*(np.zeros((1, *shape)) for shape in (buffer.obs_shape, buffer.obs_shape)),
              np.zeros((1, buffer.action_dim)), np.zeros(1), np.zeros(1), [{}])  # fmt: skip
    with pytest.raises(ValueError, match="store_physics_states=True"):
        relabel(plain, task="urlb/walker-walk-v0")
    with pytest.raises(ValueError, match="entries per state"):
        urlb_task_rewards("urlb/quadruped-walk-v0", buffer.next_physics_states[:, 0])
    with pytest.raises(ValueError, match="holds no transitions"):
        relabel(ReplayBuffer(10, buffer.observation_space, buffer.action_space), task="urlb/walker-walk-v0")
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        relabel(ReplayBuffer(10, buffer.observation_space, buffer.action_space, optimize_memory_usage=True,
                             handle_timeout_termination=False), task="urlb/walker-walk-v0")  # fmt: skip


def test_a_missing_physics_state_is_a_clear_error():
    buffer, _, _, _ = _collect(urlb_env_id("walker", "stand"))
    with pytest.raises(ValueError, match="physics_state"):
        buffer.add(np.zeros((1, *buffer.obs_shape)), np.zeros((1, *buffer.obs_shape)),
                   np.zeros((1, buffer.action_dim)), np.zeros(1), np.zeros(1), [{}])  # fmt: skip
