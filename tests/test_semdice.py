import gymnasium as gym
import numpy as np
import pytest
import shimmy
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_semdice import SEMDICE
from tests.helpers import EpisodeMarkerEnv

gym.register_envs(shimmy)

TINY = dict(
    learning_starts=64,
    batch_size=32,
    policy_kwargs=dict(net_arch=[32, 32], state_net_arch=[32, 32]),
    seed=0,
)

LOGGED = [
    "dual_loss",
    "initial_state_term",
    "divergence_term",
    "log_partition_term",
    "mean_e",
    "mean_w",
    "w_ess",
    "proposal_ess",
    "f_divergence",
    "q_loss",
    "actor_loss",
    "ent_coef",
    "alpha",
    "dual_state_entropy",
    "log_density_std",
    "density_dim",
]


def _parameters(model):
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


@pytest.mark.parametrize("f_divergence", ["soft_chisq", "chisq", "kl"])
@pytest.mark.parametrize("initial_state", ["data", "p0"])
def test_learns_on_pendulum_and_logs_every_diagnostic(f_divergence, initial_state):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", f_divergence=f_divergence, initial_state=initial_state, **TINY)
    before = _parameters(model).clone()
    model.learn(160)
    assert model._n_updates == 160 - TINY["learning_starts"]
    assert not th.equal(before, _parameters(model))
    for key in LOGGED:
        value = model.logger.name_to_value[f"train/{key}"]
        assert np.isfinite(value), key
    logged = model.logger.name_to_value
    parts = logged["train/initial_state_term"] + logged["train/divergence_term"] + logged["train/log_partition_term"]
    assert logged["train/dual_loss"] == pytest.approx(parts, rel=1e-4, abs=1e-4)
    for fraction in ("w_ess", "proposal_ess"):
        assert 1 / TINY["batch_size"] - 1e-6 <= logged[f"train/{fraction}"] <= 1.0 + 1e-6


def test_learns_on_shimmy_walker_with_dict_observations():
    env = gym.make("dm_control/walker-walk-v0")
    assert env.observation_space["height"].shape == ()
    model = SEMDICE("MultiInputPolicy", env, **TINY)
    model.learn(96)
    assert model._n_updates > 0
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (6,) and env.action_space.contains(action.astype(env.action_space.dtype))


def test_dual_loss_decreases_on_a_fixed_buffer():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", learning_starts=2000, batch_size=256, learning_rate=1e-3, seed=0)
    model.learn(2000)  # fills the buffer with random-action data, no updates yet
    losses = []
    for _ in range(250):
        model.train(gradient_steps=1, batch_size=256)
        losses.append(model.logger.name_to_value["train/dual_loss"])
    first, last = np.mean(losses[:40]), np.mean(losses[-40:])
    assert last < first - 0.03, (first, last)


def test_never_reads_rewards():
    def make(reward_scale):
        env = gym.wrappers.TransformReward(gym.make("Pendulum-v1"), lambda r: reward_scale * r + 7.0)
        model = SEMDICE("MlpPolicy", env, **TINY)
        model.learn(128)
        return model

    original, changed = make(1.0), make(-50.0)
    assert th.equal(_parameters(original), _parameters(changed))
    rewards_differ = not np.allclose(original.replay_buffer.rewards[:100], changed.replay_buffer.rewards[:100])
    assert rewards_differ


def test_same_seed_gives_identical_parameters():
    first, second = (SEMDICE("MlpPolicy", "Pendulum-v1", **TINY).learn(128) for _ in range(2))
    assert th.equal(_parameters(first), _parameters(second))
    other = SEMDICE("MlpPolicy", "Pendulum-v1", **{**TINY, "seed": 1}).learn(128)
    assert not th.equal(_parameters(first), _parameters(other))


@pytest.mark.parametrize("knn_standardize", [True, False])
def test_knn_standardize_makes_the_density_blind_to_each_dimension_scale(knn_standardize):
    observations = th.as_tensor(np.random.default_rng(0).normal(size=(256, 3)), dtype=th.float32)
    stretched = observations * th.tensor([1.0, 100.0, 0.01])
    log_densities = []
    for batch in (observations, stretched):
        model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_standardize=knn_standardize, **TINY)
        log_densities.append(model._log_density(batch).log_density)
    if knn_standardize:
        th.testing.assert_close(log_densities[0], log_densities[1], atol=1e-3, rtol=1e-4)
    else:
        assert not th.allclose(log_densities[0], log_densities[1], atol=0.1)


@pytest.mark.parametrize(("knn_dim", "expected"), [("observation", 3.0), (2, 2.0)])
def test_knn_dim_sets_the_density_exponent(knn_dim, expected):
    observations = th.as_tensor(np.random.default_rng(0).normal(size=(256, 3)), dtype=th.float32)
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_dim=knn_dim, **TINY)
    log_density, dim, _ = model._log_density(observations)
    assert float(dim) == expected
    reference = SEMDICE("MlpPolicy", "Pendulum-v1", knn_dim=1, **TINY)._log_density(observations).log_density
    th.testing.assert_close(log_density, expected * reference)


def test_knn_dim_intrinsic_finds_a_plane_in_three_dimensions(tmp_path):
    generator = np.random.default_rng(0)
    plane = np.zeros((256, 3))
    plane[:, :2] = generator.uniform(-1, 1, size=(256, 2))
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_dim="intrinsic", **TINY)
    dim = model._log_density(th.as_tensor(plane, dtype=th.float32)).dim
    assert 1.6 < float(dim) < 2.4
    model.learn(100)
    assert "train/density_dim" in model.logger.name_to_value
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    th.testing.assert_close(loaded.policy.inverse_intrinsic_dim.mean, model.policy.inverse_intrinsic_dim.mean)


def test_knn_standardize_learns_and_is_saved(tmp_path):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_standardize=True, **TINY).learn(128)
    assert float(model.policy.observation_std.count) == (128 - 64) * 32
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    assert loaded.knn_standardize
    th.testing.assert_close(loaded.policy.observation_std.std, model.policy.observation_std.std)


def test_actor_std_fixes_the_std_through_training_and_loading(tmp_path):
    policy_kwargs = dict(TINY["policy_kwargs"], actor_std=0.2)
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **{**TINY, "policy_kwargs": policy_kwargs}).learn(128)
    observations = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (50, 3)), dtype=th.float32)
    mean_before = model.actor.get_action_dist_params(observations)[0].detach()
    model.learn(64, reset_num_timesteps=False)
    mean, log_std, _ = model.actor.get_action_dist_params(observations)
    th.testing.assert_close(log_std.exp(), th.full_like(log_std, 0.2))
    assert not th.allclose(mean, mean_before)  # the mean still learns
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    assert loaded.policy.actor_std == 0.2 and not loaded.actor.log_std.weight.requires_grad


def test_save_load_gives_the_same_actions(tmp_path):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", alpha="auto", ent_coef=0.1, **TINY).learn(128)
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    observations = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        model.predict(observations, deterministic=True)[0], loaded.predict(observations, deterministic=True)[0]
    )
    assert th.equal(_parameters(model), _parameters(loaded))
    assert loaded.log_alpha.item() == pytest.approx(model.log_alpha.item())
    assert float(loaded.policy.distance_rms.rms) == pytest.approx(float(model.policy.distance_rms.rms))
    loaded.set_env(make_vec_env("Pendulum-v1", n_envs=1))
    loaded.learn(70, reset_num_timesteps=False)


def test_predict_deterministic_and_stochastic():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    obs = np.array([0.3, -0.2, 0.1], dtype=np.float32)
    deterministic = {float(model.predict(obs, deterministic=True)[0][0]) for _ in range(5)}
    stochastic = {float(model.predict(obs, deterministic=False)[0][0]) for _ in range(5)}
    assert len(deterministic) == 1 and len(stochastic) == 5


def test_vec_env_with_several_envs_and_device_auto():
    env = make_vec_env("Pendulum-v1", n_envs=3, seed=0)
    model = SEMDICE("MlpPolicy", env, device="auto", **TINY)
    model.learn(300)
    assert model.num_timesteps == 300
    assert model.device.type == ("cuda" if th.cuda.is_available() else "cpu")
    assert model.replay_buffer.observations.shape[1] == 3


def test_callbacks_progress_bar_and_tensorboard(tmp_path):
    class CountSteps(BaseCallback):
        calls = 0

        def _on_step(self) -> bool:
            CountSteps.calls += 1
            return True

    model = SEMDICE("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path), **TINY)
    model.learn(100, callback=CountSteps(), progress_bar=True, tb_log_name="semdice")
    assert CountSteps.calls == 100
    event_files = list(tmp_path.glob("semdice_1/events.out.tfevents.*"))
    assert event_files and event_files[0].stat().st_size > 0


def test_learning_rate_schedule_and_gradient_penalties():
    model = SEMDICE(
        "MlpPolicy",
        "Pendulum-v1",
        learning_rate=lambda progress: 1e-3 * progress,
        nu_grad_penalty=1.0,
        mu_grad_penalty=1.0,
        grad_penalty_threshold=0.1,
        **TINY,
    )
    model.learn(128)
    assert model.policy.dual_optimizer.param_groups[0]["lr"] < 1e-3 * 0.6
    assert np.isfinite(model.logger.name_to_value["train/dual_loss"])


@pytest.mark.parametrize(
    "action_space", [spaces.Discrete(3), spaces.MultiDiscrete([2, 3])], ids=["discrete", "multi-discrete"]
)
def test_discrete_action_spaces_are_refused(action_space):
    class DiscreteEnv(EpisodeMarkerEnv):
        def __init__(self):
            super().__init__()
            self.action_space = action_space

    with pytest.raises(ValueError, match="continuous .Box. action space"):
        SEMDICE("MlpPolicy", DiscreteEnv())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(alpha=0.0), "alpha must be > 0"),
        (dict(alpha=-1.0), "alpha must be > 0"),
        (dict(alpha="sometimes"), "alpha='sometimes' is not understood"),
        (dict(ent_coef=-0.1), "ent_coef must be > 0"),
        (dict(f_divergence="hellinger"), "Unknown f_divergence 'hellinger'"),
        (dict(batch_size=6, knn_k=6), "batch_size=6 must exceed knn_k=6"),
        (dict(initial_state="uniform"), "initial_state='uniform'"),
        (dict(knn_dim="manifold"), "knn_dim='manifold' is not one of"),
        (dict(knn_dim=0), "knn_dim must be 'observation' or 'intrinsic' or a positive int, got 0"),
        (dict(knn_dim="intrinsic", knn_k=1), "set knn_k >= 2"),
        (dict(policy_kwargs=dict(actor_std=0.0)), "actor_std must be > 0"),
        (dict(policy_kwargs=dict(actor_std=0.2), use_sde=True), "drop actor_std or use_sde"),
    ],
)
def test_bad_arguments_get_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SEMDICE("MlpPolicy", "Pendulum-v1", **kwargs)


def test_image_observations_with_mlp_policy_are_refused():
    class ImageEnv(EpisodeMarkerEnv):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)

    with pytest.raises(ValueError, match="state-based.*images"):
        SEMDICE("MlpPolicy", ImageEnv(), buffer_size=256)


def test_dict_observations_with_mlp_policy_point_to_multi_input_policy():
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        SEMDICE("MlpPolicy", EpisodeMarkerEnv(dict_observations=True))


def test_nan_in_a_loss_names_the_term_and_the_update_and_changes_no_weight():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    model.learn(70)
    with th.no_grad():
        model.mu_net.value_net[-1].bias.fill_(float("nan"))
    before = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    with pytest.raises(FloatingPointError, match=r"dual loss's f-divergence term is nan at update 7 \(env step 70\)"):
        model.train(gradient_steps=1, batch_size=32)
    for name, parameter in model.policy.named_parameters():
        assert th.equal(parameter, before[name]) or th.isnan(before[name]).any(), name
        assert th.isfinite(parameter).all() or name == "mu_net.value_net.5.bias", name


@pytest.mark.parametrize("domain", ["walker", "quadruped", "jaco"])
def test_learns_on_each_urlb_pretraining_id(domain):
    import sb3_semdice.envs  # noqa: F401

    model = SEMDICE("MlpPolicy", f"urlb/{domain}-pretrain-v0", **TINY)
    model.learn(300)
    assert model._n_updates == 300 - TINY["learning_starts"]
    assert np.isfinite(model.logger.name_to_value["train/dual_loss"])
    assert np.all(model.replay_buffer.rewards[:300] == 0)  # the pre-training ids pay nothing
