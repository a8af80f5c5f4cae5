"""SEMDICE from pixels: CnnPolicy and image Dicts, SB3's way (after SB3's tests/test_cnn.py and test_dict_env.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.envs import FakeImageEnv, SimpleMultiObsEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.torch_layers import NatureCNN
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    SubprocVecEnv,
    VecFrameStack,
    VecNormalize,
    VecTransposeImage,
    is_vecenv_wrapped,
)

from sb3_semdice import SEMDICE
from sb3_semdice.common.augmentation import random_shift
from sb3_semdice.common.torch_layers import CombinedDictExtractor, FlattenDictExtractor
from sb3_semdice.finetune import init_from_semdice, make_finetune_model
from sb3_semdice.finetune.handoff import finetune_kwargs

# Tiny networks and batches: every update runs the CNNs of the actor, the Q network, nu, mu and the k-NN space.
FAST = dict(buffer_size=250, learning_starts=64, batch_size=16, train_freq=8, seed=1)
NETS = dict(net_arch=[16], state_net_arch=[16])


class DictImageEnv(gym.Env):
    """SB3's DummyDictEnv (an image, a vector and a discrete entry), with a scalar entry as dm-control has."""

    def __init__(self, channel_last: bool = False):
        super().__init__()
        image_shape = (36, 36, 1) if channel_last else (1, 36, 36)
        self.observation_space = spaces.Dict(
            {
                "img": spaces.Box(0, 255, image_shape, np.uint8),
                "vec": spaces.Box(-1, 1, (2,), np.float32),
                "discrete": spaces.Discrete(4),
                "height": spaces.Box(-1, 1, (), np.float32),
            }
        )
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.observation_space.seed(seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def image_env(channel_first: bool = False, size: int = 36) -> FakeImageEnv:
    return FakeImageEnv(
        screen_height=size, screen_width=size, n_channels=1, discrete=False, channel_first=channel_first
    )


def cnn_kwargs(**policy_kwargs) -> dict:
    return dict(**FAST, policy_kwargs=dict(**NETS, features_extractor_kwargs=dict(features_dim=16), **policy_kwargs))


def parameters(module: th.nn.Module) -> list[th.Tensor]:
    return [parameter.detach().clone() for parameter in module.parameters()]


def assert_same(params: list[th.Tensor], other: list[th.Tensor]) -> None:
    assert len(params) == len(other) > 0
    for param, other_param in zip(params, other, strict=True):
        assert th.equal(param, other_param)


@pytest.mark.parametrize("share_features_extractor", [False, True])
def test_cnn_policy_learns_saves_loads_and_predicts(tmp_path, share_features_extractor):
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=False)
    model = SEMDICE("CnnPolicy", env, **cnn_kwargs(share_features_extractor=share_features_extractor))
    nu_before = parameters(model.nu_net.features_extractor)
    density_before = parameters(model.policy.density_encoder)
    model.learn(200)

    # FakeImageEnv is channel-last: SB3 wraps it in VecTransposeImage, and predict transposes a channel-last image.
    assert is_vecenv_wrapped(model.get_env(), VecTransposeImage)
    assert isinstance(model.actor.features_extractor, NatureCNN)
    assert (model.critic.features_extractor is model.actor.features_extractor) == share_features_extractor
    # nu and mu have extractors of their own, which the dual trains.
    extractors = {id(net.features_extractor) for net in (model.actor, model.nu_net, model.mu_net)}
    assert len(extractors) == 3
    assert not all(th.equal(a, b) for a, b in zip(nu_before, parameters(model.nu_net.features_extractor), strict=True))
    # The k-NN space is a frozen random CNN, in no optimizer.
    assert model.policy.knn_features == "random"
    assert isinstance(model.policy.density_encoder, NatureCNN)
    assert_same(density_before, parameters(model.policy.density_encoder))
    optimized = {id(p) for o in model._named_optimizers().values() for g in o.param_groups for p in g["params"]}
    assert not optimized & {id(p) for p in model.policy.density_encoder.parameters()}

    obs, _ = env.reset(seed=0)
    for _ in range(5):
        model.predict(obs, deterministic=False)
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "cnn.zip")
    loaded = SEMDICE.load(tmp_path / "cnn.zip")
    np.testing.assert_allclose(action, loaded.predict(obs, deterministic=True)[0])
    assert_same(parameters(model.policy.density_encoder), parameters(loaded.policy.density_encoder))
    assert loaded.policy.share_features_extractor == share_features_extractor


def test_channel_first_images_are_not_transposed():
    env = image_env(channel_first=True)
    model = SEMDICE("CnnPolicy", env, **cnn_kwargs()).learn(100)
    assert not is_vecenv_wrapped(model.get_env(), VecTransposeImage)
    obs, _ = env.reset(seed=0)
    assert model.predict(obs, deterministic=True)[0].shape == env.action_space.shape


@pytest.mark.parametrize("normalize_images", [True, False])
def test_image_like_float_input(normalize_images):
    """As SB3's: normalised images pass only with normalize_images=False, which skips SB3's dtype and bounds checks."""
    vec_env = VecNormalize(DummyVecEnv([lambda: image_env(channel_first=True)]))
    kwargs = cnn_kwargs(normalize_images=normalize_images)
    if normalize_images:
        with pytest.raises(AssertionError):
            SEMDICE("CnnPolicy", vec_env, **kwargs)
    else:
        model = SEMDICE("CnnPolicy", vec_env, **kwargs).learn(100)
        assert model.policy.knn_features == "random"


@pytest.mark.parametrize("channel_last", [False, True])
def test_image_dict_learns_saves_loads_and_predicts(tmp_path, channel_last):
    env = gym.wrappers.TimeLimit(DictImageEnv(channel_last), 50)
    policy_kwargs = dict(**NETS, features_extractor_kwargs=dict(cnn_output_dim=8))
    model = SEMDICE("MultiInputPolicy", env, gamma=0.5, policy_kwargs=policy_kwargs, **FAST).learn(128)
    assert isinstance(model.actor.features_extractor, CombinedDictExtractor)
    assert isinstance(model.actor.features_extractor.extractors["img"], NatureCNN)
    # The k-NN space: the image through a frozen random CNN (8), the vector (2), the one-hot discrete (4), the scalar.
    assert model.policy.density_encoder.features_dim == 8 + 2 + 4 + 1
    evaluate_policy(model, env, n_eval_episodes=2, warn=False)

    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "dict.zip")
    np.testing.assert_allclose(action, SEMDICE.load(tmp_path / "dict.zip").predict(obs, deterministic=True)[0])


def test_state_dicts_keep_the_flat_extractor():
    env = gym.wrappers.TimeLimit(DictImageEnv(), 50)
    state_env = gym.wrappers.FilterObservation(env, ["vec", "height"])
    model = SEMDICE("MultiInputPolicy", state_env, policy_kwargs=NETS, **FAST)
    assert isinstance(model.actor.features_extractor, FlattenDictExtractor)
    assert model.policy.knn_features == "observation" and model.policy.shares_flat_features


def test_image_dict_with_frame_stack_and_vec_normalize():
    stacked = VecFrameStack(
        DummyVecEnv([lambda: SimpleMultiObsEnv(random_start=True, discrete_actions=False, channel_last=True)]),
        n_stack=3,
        channels_order={"vec": None, "img": "last"},
    )
    normalized = VecNormalize(DummyVecEnv([lambda: gym.wrappers.TimeLimit(DictImageEnv(), 50)]), norm_obs_keys=["vec"])
    policy_kwargs = dict(**NETS, features_extractor_kwargs=dict(cnn_output_dim=8))
    for env in (stacked, normalized):
        model = SEMDICE("MultiInputPolicy", env, gamma=0.5, policy_kwargs=policy_kwargs, **FAST).learn(100)
        evaluate_policy(model, env, n_eval_episodes=2, warn=False)
        assert model._n_updates > 0


def test_image_dict_with_subprocesses():
    env = SubprocVecEnv([lambda: gym.wrappers.TimeLimit(DictImageEnv(), 50)] * 2, start_method="fork")
    try:
        policy_kwargs = dict(**NETS, features_extractor_kwargs=dict(cnn_output_dim=8))
        model = SEMDICE("MultiInputPolicy", env, gamma=0.5, policy_kwargs=policy_kwargs, **FAST).learn(128)
        assert model._n_updates > 0
    finally:
        env.close()


def test_random_shift_moves_each_image_by_whole_pixels_with_a_replicated_border():
    th.manual_seed(0)
    images = th.randint(0, 256, (8, 3, 10, 12), dtype=th.uint8)
    shifted = random_shift(images, 2)
    assert shifted.dtype == th.uint8 and shifted.shape == images.shape
    padded = F.pad(images.float(), (2, 2, 2, 2), mode="replicate").to(th.uint8)
    offsets = []
    for index in range(len(images)):
        matches = [
            (row, column)
            for row in range(5)
            for column in range(5)
            if th.equal(padded[index, :, row : row + 10, column : column + 12], shifted[index])
        ]
        assert matches, f"image {index} is no shift of its padded original"
        offsets.append(matches[0])
    # One offset per sample, not one for the batch.
    assert len(set(offsets)) > 1


def test_random_shift_augments_what_the_networks_read_not_the_knn_space(monkeypatch):
    model = SEMDICE("CnnPolicy", image_env(), **cnn_kwargs(random_shift=4)).learn(100)
    assert model._n_updates > 0
    batch = model.replay_buffer.sample(16)
    augmented = model._augmented(batch)
    assert not th.equal(augmented.observations, batch.observations)
    assert not th.equal(augmented.next_observations, batch.next_observations)
    assert th.equal(augmented.actions, batch.actions)
    # The k-NN space reads the stored images, the actor the shifted ones.
    seen: dict[str, list[th.Tensor]] = {"knn": [], "actor": []}
    flat_observations, action_log_prob = model.policy.flat_observations, model.actor.action_log_prob
    monkeypatch.setattr(
        model.policy, "flat_observations", lambda obs: seen["knn"].append(obs) or flat_observations(obs)
    )
    monkeypatch.setattr(model.actor, "action_log_prob", lambda obs: seen["actor"].append(obs) or action_log_prob(obs))
    model._update(batch)
    assert th.equal(seen["knn"][0], batch.observations)
    assert not th.equal(seen["actor"][0], batch.observations)


def test_pixel_knobs_are_checked():
    with pytest.raises(ValueError, match=r"random_shift.*holds none"):
        SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(random_shift=4))
    with pytest.raises(ValueError, match=r"random_shift'\] must be >= 0"):
        SEMDICE("CnnPolicy", image_env(), **cnn_kwargs(random_shift=-1))
    with pytest.raises(TypeError, match=r"random_shift'\] must be an int"):
        SEMDICE("CnnPolicy", image_env(), **cnn_kwargs(random_shift=2.5))
    with pytest.raises(ValueError, match=r"knn_features'\] must be one of"):
        SEMDICE("CnnPolicy", image_env(), **cnn_kwargs(knn_features="learned"))


def test_random_shift_without_kornia_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "kornia.augmentation", None)  # what an uninstalled module imports as
    with pytest.raises(ImportError, match=r"random_shift.*kornia.*sb3-semdice\[pixels\]"):
        SEMDICE("CnnPolicy", image_env(), **cnn_kwargs(random_shift=4))


def test_knn_features_observation_uses_the_raw_pixels():
    model = SEMDICE("CnnPolicy", image_env(), **cnn_kwargs(knn_features="observation"))
    assert model.policy.density_encoder.features_dim == 36 * 36
    assert model.fixed_density_dim.item() == 36 * 36


@pytest.mark.parametrize("share_features_extractor", [False, True])
def test_cnn_hand_off_to_sac_keeps_the_cnn_weights(tmp_path, share_features_extractor):
    env = image_env(channel_first=True)
    semdice = SEMDICE("CnnPolicy", env, **cnn_kwargs(share_features_extractor=share_features_extractor)).learn(100)
    semdice.save(tmp_path / "semdice.zip")
    for pretrained in (semdice, tmp_path / "semdice.zip"):
        model = make_finetune_model("sac", env, pretrained, warm_start=False, **FAST)
        assert isinstance(model.policy, SAC.policy_aliases["CnnPolicy"])
        assert isinstance(model.actor.features_extractor, NatureCNN)
        assert model.policy.share_features_extractor == share_features_extractor
        # The actor exactly; the critic and its target start from SEMDICE's critic's features.
        assert_same(parameters(model.actor), parameters(semdice.actor))
        for critic in (model.critic, model.critic_target):
            assert_same(parameters(critic.features_extractor), parameters(semdice.critic.features_extractor))
        obs = np.stack([env.reset(seed=seed)[0] for seed in range(4)])
        np.testing.assert_allclose(
            model.predict(obs, deterministic=True)[0], semdice.predict(obs, deterministic=True)[0], atol=1e-6
        )
    model.learn(100)
    assert model._n_updates > 0


def test_a_channel_last_image_env_fine_tunes_as_it_pre_trained():
    # SB3 transposes a channel-last env for both models, so the hand-off compares it as SB3 will see it.
    env = image_env(channel_first=False)
    semdice = SEMDICE("CnnPolicy", env, **cnn_kwargs()).learn(100)
    model = make_finetune_model("sac", env, semdice, warm_start=False, **FAST)
    assert_same(parameters(model.actor), parameters(semdice.actor))
    with pytest.raises(ValueError, match="observation spaces differ"):
        make_finetune_model("sac", image_env(channel_first=False, size=40), semdice, warm_start=False, **FAST)


def test_image_dict_hand_off_to_sac_keeps_the_cnn_weights():
    env = gym.wrappers.TimeLimit(DictImageEnv(), 50)
    policy_kwargs = dict(**NETS, features_extractor_kwargs=dict(cnn_output_dim=8))
    semdice = SEMDICE("MultiInputPolicy", env, policy_kwargs=policy_kwargs, **FAST).learn(100)
    model = SAC(env=env, **finetune_kwargs("sac", semdice), **FAST)
    init_from_semdice(model, semdice)
    assert isinstance(model.actor.features_extractor, CombinedDictExtractor)
    assert_same(parameters(model.actor), parameters(semdice.actor))
    assert_same(parameters(model.critic.features_extractor), parameters(semdice.critic.features_extractor))
    model.learn(80)
    assert model._n_updates > 0


# Runs with MUJOCO_GL=egl in a fresh process: the tests' own process fixed MUJOCO_GL=disable at dm-control's import.
PIXEL_ENV_SCRIPT = """
import numpy as np
from dm_control import suite

try:
    suite.load("walker", "walk").physics.render(height=8, width=8)
except Exception as error:
    print(f"SKIP: no OpenGL rendering with MUJOCO_GL=egl ({type(error).__name__}: {error})")
    raise SystemExit(0)

import gymnasium as gym
from sb3_semdice.envs import make_pixel_env
from sb3_semdice.envs.registration import make_env

pixels, state = make_pixel_env("walker", "walk", seed=3, size=32), make_env("walker", "walk", seed=3)
obs, info = pixels.reset(seed=3)
state_obs, _ = state.reset(seed=3)
assert obs.shape == (9, 32, 32) and obs.dtype == np.uint8, obs.shape
np.testing.assert_array_equal(info["state"], state_obs)
rng = np.random.default_rng(0)
for _ in range(5):
    action = rng.uniform(-1, 1, pixels.action_space.shape).astype(np.float32)
    obs, reward, _, _, info = pixels.step(action)
    total = 0.0
    for _ in range(2):  # the action repeat
        state_obs, state_reward, _, _, _ = state.step(action)
        total += state_reward
    np.testing.assert_array_equal(info["state"], state_obs)
    assert reward == total, (reward, total)
assert obs[-3:].std() > 0 and not np.array_equal(obs[:3], obs[-3:])

env = gym.make("urlb/quadruped-pretrain-pixels-v0", size=16)  # camera 2
obs, info = env.reset(seed=0)
assert obs.shape == (9, 16, 16), obs.shape
obs, reward, _, _, info = env.step(env.action_space.sample())
assert reward == 0.0 and "task_reward" in info and info["state"].shape == (78,), info["state"].shape
print("OK")
"""


def test_pixel_env_reports_the_state_env_s_proprioceptive_state():
    environment = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-c", PIXEL_ENV_SCRIPT], capture_output=True, text=True, env=environment, timeout=300
    )
    assert result.returncode == 0, result.stderr
    if result.stdout.startswith("SKIP"):
        pytest.skip(result.stdout.strip())
    assert result.stdout.strip().endswith("OK")
