"""URLB environments: registration, gymnasium/SB3 API conformance, task rewards, rendering."""

import os
import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_semdice.envs import (
    DOMAINS,
    EPISODE_STEPS,
    PRETRAIN_TASKS,
    TASKS,
    URLBWrapper,
    make_urlb_env,
    register_urlb_envs,
    urlb_env_id,
)
from sb3_semdice.envs.registration import PRETRAIN

ALL_IDS = [urlb_env_id(domain, task) for domain in DOMAINS for task in [*TASKS[domain], PRETRAIN]]
OBS_DIMS = {"walker": 24, "quadruped": 78, "jaco": 45}


def _domain(env_id: str) -> str:
    return env_id.removeprefix("urlb/").split("-")[0]


@pytest.fixture(scope="module", params=ALL_IDS)
def env(request):
    env = gym.make(request.param)
    yield env
    env.close()


def test_registration_and_constants():
    assert set(TASKS) == set(DOMAINS)
    for domain in DOMAINS:
        assert len(TASKS[domain]) == 4
        assert PRETRAIN_TASKS[domain] in TASKS[domain]
    assert len(ALL_IDS) == 15
    for env_id in ALL_IDS:
        assert gym.spec(env_id).max_episode_steps == EPISODE_STEPS[_domain(env_id)]


def test_reset_seed_determinism(env):
    first, _ = env.reset(seed=3)
    env.step(env.action_space.sample())
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    # Every domain randomises its initial state, so another seed must give another start.
    assert not np.allclose(first, other)


def test_random_steps(env):
    reward_free = env.spec.id.endswith(f"-{PRETRAIN}-v0")
    observation, _ = env.reset(seed=0)
    env.action_space.seed(0)
    assert observation.shape == (OBS_DIMS[_domain(env.spec.id)],)
    assert observation in env.observation_space
    task = env.unwrapped.task
    for _ in range(20):
        observation, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert observation.dtype == np.float32
        assert observation in env.observation_space
        assert not (terminated or truncated)
        assert isinstance(reward, float)
        # The reward (or, reward-free, the reported task reward) is the dm-control task's for this state.
        task_reward = task.get_reward(env.unwrapped.physics)
        if reward_free:
            assert reward == 0.0
            assert info["task_reward"] == pytest.approx(task_reward)
            assert 0.0 <= info["task_reward"] <= 1.0
        else:
            assert "task_reward" not in info
            assert reward == pytest.approx(task_reward)
            assert 0.0 <= reward <= 1.0


def test_gymnasium_check_env(env):
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        gym_check_env(env, skip_render_check=True)
    # Only the warnings inherent to a wrapped dm-control env: the wrappers, and unbounded observations.
    expected = ("is different from the unwrapped version", "minimum value is -infinity", "maximum value is infinity")
    # A ResourceWarning comes from the garbage collector, for whatever object of an earlier test it collects then
    # (e.g. a database connection of the distributed tests), not from the env.
    unexpected = [
        str(w.message)
        for w in record
        if w.category is not ResourceWarning and not any(text in str(w.message) for text in expected)
    ]
    assert not unexpected


def test_sb3_check_env(env):
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True)
    assert not [str(w.message) for w in record]


@pytest.mark.parametrize("domain", DOMAINS)
def test_pretrain_reports_the_pretrain_task_reward(domain):
    pretrain = make_urlb_env(domain, PRETRAIN, seed=5)
    task = make_urlb_env(domain, PRETRAIN_TASKS[domain], seed=5)
    pretrain.reset(seed=5)
    task.reset(seed=5)
    rng = np.random.default_rng(0)
    task_rewards, pretrain_rewards = [], []
    for _ in range(10):
        action = rng.uniform(-1, 1, size=pretrain.action_space.shape).astype(np.float32)
        task_rewards.append(task.step(action)[1])
        _, reward, _, _, info = pretrain.step(action)
        assert reward == 0.0
        pretrain_rewards.append(info["task_reward"])
    np.testing.assert_allclose(pretrain_rewards, task_rewards)


@pytest.mark.parametrize(("domain", "task"), [("walker", "stand"), ("quadruped", "walk"), ("jaco", "reach_top_left")])
def test_episode_length_matches_dm_control(domain, task):
    env = make_urlb_env(domain, task, seed=0)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    steps = 0
    truncated = False
    while not truncated and steps < EPISODE_STEPS[domain] + 1:
        _, _, terminated, truncated, info = env.step(zero)
        steps += 1
        assert not terminated
    assert truncated and steps == EPISODE_STEPS[domain]
    # The dm-control environment ends its episode on the same step (Shimmy reports a LAST time step).
    assert info["timestep.step_type"].last()
    env.close()


def test_scalar_entries_flatten_in_space_key_order():
    flat_env = make_urlb_env("walker", "flip")
    dict_env = make_urlb_env("walker", "flip", flatten=False)
    flat, _ = flat_env.reset(seed=1)
    as_dict, _ = dict_env.reset(seed=1)
    assert isinstance(dict_env.observation_space, gym.spaces.Dict)
    assert dict_env.observation_space["height"].shape == ()
    expected = np.concatenate([np.atleast_1d(as_dict[key]) for key in dict_env.observation_space.spaces])
    np.testing.assert_array_equal(flat, expected.astype(np.float32))
    # "height" sorts first among orientations/height/velocity, and is the torso height.
    assert flat[0] == pytest.approx(dict_env.unwrapped.physics.torso_height())


def test_actions_rescaled_to_native_bounds():
    env = make_urlb_env("quadruped", "walk")
    env.reset(seed=0)
    native = env.unwrapped.action_space
    assert not np.allclose(native.high, 1.0), "quadruped's native bounds should not all be +/-1"
    wrapper = env.get_wrapper_attr("action")
    np.testing.assert_allclose(wrapper(-np.ones(12)), native.low)
    np.testing.assert_allclose(wrapper(np.ones(12)), native.high)
    np.testing.assert_allclose(wrapper(np.full(12, 5.0)), native.high)
    action = np.linspace(-1, 1, 12, dtype=np.float32)
    env.step(action)
    expected = native.low + (action + 1) / 2 * (native.high - native.low)
    np.testing.assert_allclose(env.unwrapped.physics.data.ctrl, expected, rtol=1e-6)


def test_wrapper_on_shimmy_ids_matches_urlb_ids():
    import shimmy  # noqa: F401  (registers Shimmy's dm_control/... ids)

    shimmy_env = URLBWrapper(gym.make("dm_control/quadruped-walk-v0"))
    urlb_env = gym.make("urlb/quadruped-walk-v0")
    assert shimmy_env.observation_space == urlb_env.observation_space
    assert shimmy_env.action_space == urlb_env.action_space
    np.testing.assert_array_equal(shimmy_env.reset(seed=2)[0], urlb_env.reset(seed=2)[0])
    sb3_check_env(shimmy_env)


def test_seeded_make_reproducible_without_reset_seed():
    first = make_urlb_env("quadruped", "stand", seed=7).reset()[0]
    same = make_urlb_env("quadruped", "stand", seed=7).reset()[0]
    other = make_urlb_env("quadruped", "stand", seed=8).reset()[0]
    np.testing.assert_array_equal(first, same)
    assert not np.allclose(first, other)


def test_unknown_names_raise_clear_errors():
    with pytest.raises(ValueError, match="valid tasks: stand, walk, run, flip, pretrain"):
        make_urlb_env("walker", "fly")
    with pytest.raises(ValueError, match="valid domains: walker, quadruped, jaco"):
        make_urlb_env("cheetah", "run")
    with pytest.raises(ValueError, match="reach_top_left"):
        urlb_env_id("jaco", "reach_middle")
    with pytest.raises(gym.error.NameNotFound):
        gym.make("urlb/walker-fly-v0")


# ---- reward logic, by setting the physics state directly ----


def test_walker_flip_rewards_forward_spin():
    from sb3_semdice.envs.walker import Flip

    env = make_urlb_env("walker", "flip")
    env.reset(seed=0)
    physics, task = env.unwrapped.physics, env.unwrapped.task
    assert isinstance(task, Flip)

    def reward_standing_with_spin(spin: float) -> tuple[float, float]:
        # qpos 0 is the upright standing pose (torso at 1.3 m), so only the spin term varies.
        with physics.reset_context():
            physics.named.data.qvel["rooty"] = spin
        return task.get_reward(physics), physics.torso_angular_momentum()

    rest_reward, rest_momentum = reward_standing_with_spin(0.0)
    spin_reward, spin_momentum = reward_standing_with_spin(10.0)
    backward_reward, backward_momentum = reward_standing_with_spin(-10.0)
    assert rest_momentum == pytest.approx(0.0)
    assert spin_momentum > 5.0 and backward_momentum < -5.0
    assert rest_reward == pytest.approx(1 / 6)
    assert spin_reward == pytest.approx(1.0)
    assert backward_reward == pytest.approx(rest_reward)


def _set_quadruped_pose(physics, quaternion, lift: float = 0.0) -> None:
    from dm_control.suite.quadruped import _find_non_contacting_height

    _find_non_contacting_height(physics, np.asarray(quaternion, dtype=np.float64))
    with physics.reset_context():
        physics.named.data.qpos["root"][:3] = (0.0, 0.0, physics.named.data.qpos["root"][2] + lift)
        physics.named.data.qpos["root"][3:] = quaternion


UPRIGHT, SIDEWAYS, UPSIDE_DOWN = (1, 0, 0, 0), (np.sqrt(0.5), np.sqrt(0.5), 0, 0), (0, 1, 0, 0)


def test_quadruped_stand_rewards_uprightness():
    from sb3_semdice.envs.quadruped import Stand

    env = make_urlb_env("quadruped", "stand")
    env.reset(seed=0)
    physics, task = env.unwrapped.physics, env.unwrapped.task
    assert isinstance(task, Stand)
    rewards = []
    for quaternion in (UPRIGHT, SIDEWAYS, UPSIDE_DOWN):
        _set_quadruped_pose(physics, quaternion)
        rewards.append(task.get_reward(physics))
    np.testing.assert_allclose(rewards, [1.0, 0.5, 0.0], atol=1e-6)


def test_quadruped_jump_rewards_lifted_centre_of_mass():
    from sb3_semdice.envs.quadruped import Jump

    env = make_urlb_env("quadruped", "jump")
    env.reset(seed=0)
    physics, task = env.unwrapped.physics, env.unwrapped.task
    assert isinstance(task, Jump)
    _set_quadruped_pose(physics, UPRIGHT)
    resting_height, resting = physics.center_of_mass_height(), task.get_reward(physics)
    _set_quadruped_pose(physics, UPRIGHT, lift=1.0)
    lifted_height, lifted = physics.center_of_mass_height(), task.get_reward(physics)
    _set_quadruped_pose(physics, UPSIDE_DOWN, lift=1.0)
    upside_down = task.get_reward(physics)
    assert lifted_height > 1.0 > resting_height
    assert resting == pytest.approx(0.5 + 0.5 * resting_height)
    assert lifted == pytest.approx(1.0)
    assert upside_down == pytest.approx(0.0)


@pytest.mark.parametrize("task_name", TASKS["jaco"])
def test_jaco_target_position(task_name):
    env = make_urlb_env("jaco", task_name)
    env.reset(seed=0)
    task = env.unwrapped.task
    x_sign = -1 if task_name.endswith("left") else 1
    y_sign = 1 if "_top_" in task_name else -1
    expected = (0.09 * x_sign, 0.09 * y_sign, 0.001)
    np.testing.assert_allclose(env.unwrapped.physics.bind(task._target).xpos, expected)
    np.testing.assert_allclose(task.target_position, expected)


def test_jaco_reach_rewards_tcp_on_target():
    from dm_control.manipulation.shared import workspaces

    from sb3_semdice.envs.jaco import TARGETS

    env = make_urlb_env("jaco", "reach_top_left")
    env.reset(seed=0)
    physics, task = env.unwrapped.physics, env.unwrapped.task
    random_state = np.random.RandomState(0)

    def reward_with_tcp_at(position) -> tuple[float, float]:
        # Inverse kinematics puts the hand's tool-centre point at `position`, pointing down.
        solved = task.arm.set_site_to_xpos(
            physics, random_state, task.hand.tool_center_point, np.asarray(position), workspaces.DOWN_QUATERNION
        )
        assert solved
        physics.forward()
        distance = np.linalg.norm(physics.bind(task.hand.tool_center_point).xpos - task.target_position)
        return task.get_reward(physics), distance

    on_target, on_distance = reward_with_tcp_at(task.target_position + np.array([0.0, 0.0, 0.02]))
    near, near_distance = reward_with_tcp_at(task.target_position + np.array([0.0, 0.0, 0.075]))
    far, far_distance = reward_with_tcp_at(TARGETS["reach_bottom_right"])
    assert on_distance < 0.05 and on_target == pytest.approx(1.0)
    assert 0.06 < near_distance < 0.09 and 0.05 < near < 0.95
    assert far_distance > 0.2 and far < 1e-6

    # The same state, stepped with zero joint velocities, still pays through the gymnasium interface.
    reward_with_tcp_at(task.target_position + np.array([0.0, 0.0, 0.02]))
    assert env.step(np.zeros(env.action_space.shape, dtype=np.float32))[1] > 0.9


# ---- things that need a fresh interpreter (MUJOCO_GL is read once, when dm-control is imported) ----


def _run_python(code: str, **env_vars: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env={**os.environ, **env_vars},
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_import_does_not_import_dm_control():
    result = _run_python(
        """
        import sys
        import sb3_semdice.envs
        assert "dm_control" not in sys.modules
        """
    )
    assert result.returncode == 0, result.stderr


def test_rgb_array_rendering_with_egl():
    probe = _run_python(
        """
        from dm_control import mujoco
        mujoco.Physics.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>").render()
        """,
        MUJOCO_GL="egl",
    )
    if probe.returncode != 0:
        pytest.skip(f"EGL rendering unavailable: {probe.stderr.strip().splitlines()[-1:]}")
    result = _run_python(
        """
        import gymnasium as gym
        import sb3_semdice.envs
        for env_id in ("urlb/walker-flip-v0", "urlb/quadruped-jump-v0", "urlb/jaco-reach_top_left-v0"):
            env = gym.make(env_id, render_mode="rgb_array", render_kwargs={"width": 64, "height": 48})
            env.reset(seed=0)
            frame = env.render()
            assert frame.shape == (48, 64, 3) and frame.dtype.name == "uint8", (env_id, frame.shape)
            assert frame.std() > 1.0, env_id
            env.close()
        """,
        MUJOCO_GL="egl",
    )
    assert result.returncode == 0, result.stderr


def test_plugin_entry_point_registers_the_ids_in_a_fresh_interpreter():
    # What gymnasium 0.29's plugin loader does on `import gymnasium`; gymnasium 1.0 no longer loads plugins.
    result = _run_python(
        """
        import sys
        from importlib.metadata import entry_points
        import gymnasium as gym
        assert "urlb/walker-walk-v0" not in gym.registry or hasattr(gym.envs.registration, "load_plugin_envs")
        (plugin,) = [ep for ep in entry_points(group="gymnasium.envs") if ep.value.startswith("sb3_semdice.")]
        assert plugin.name == "__root__", plugin.name
        plugin.load()()
        assert gym.spec("urlb/walker-walk-v0").max_episode_steps == 1000
        assert "dm_control" not in sys.modules
        """
    )
    assert result.returncode == 0, result.stderr


def test_ids_work_after_importing_only_gymnasium():
    # Gymnasium < 1.0 registers the ids through the plugin entry point on import; from 1.0 on, the module-qualified
    # id imports the package that registers them.
    result = _run_python(
        """
        import warnings
        import gymnasium as gym
        plugins = hasattr(gym.envs.registration, "load_plugin_envs")
        env_id = "urlb/walker-walk-v0" if plugins else "sb3_semdice.envs:urlb/walker-walk-v0"
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            env = gym.make(env_id)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (24,), obs.shape
        env.close()
        # The 15 state-based ids, and each from pixels.
        assert len([env_id for env_id in gym.registry if env_id.startswith("urlb/")]) == 2 * 15
        """,
        MUJOCO_GL="disable",
    )
    assert result.returncode == 0, result.stderr


def test_registering_twice_keeps_the_ids_without_warnings():
    spec = gym.spec("urlb/walker-walk-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_urlb_envs()
    assert gym.spec("urlb/walker-walk-v0") is spec
