"""SEMDICE -> SAC/TD3 hand-off and warm start: exact copies, clear refusals, training afterwards."""

import io
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import RescaleAction
from stable_baselines3 import DDPG, PPO, SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise
from torch import nn

from sb3_semdice import SEMDICE
from sb3_semdice.common.torch_layers import FlattenDictExtractor
from sb3_semdice.finetune import (
    WarmStart,
    WarmStartDDPG,
    WarmStartSAC,
    WarmStartTD3,
    init_from_semdice,
    load_semdice,
    main,
    make_finetune_model,
)
from tests.helpers import FINETUNE_FAST, SMALL_ARCH, MoveRightEnv, constant_prior, pretrained_semdice, small


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # Tiny networks gain nothing from threads, and on a shared CPU lose much to contention.
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def semdice() -> SEMDICE:
    return pretrained_semdice()


@pytest.fixture(scope="module")
def semdice_zip(semdice, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pretrained") / "semdice.zip"
    semdice.save(path)
    return path


def _sample(space: gym.Space, n: int = 1000):
    space.seed(0)
    samples = [space.sample() for _ in range(n)]
    if isinstance(space, gym.spaces.Dict):
        return {key: np.stack([sample[key] for sample in samples]) for key in space.spaces}
    return np.stack(samples)


def _deterministic_actions(model, observations) -> np.ndarray:
    return model.predict(observations, deterministic=True)[0]


def _assert_same_sac_actor(model: SAC, semdice: SEMDICE, observations) -> None:
    obs = semdice.policy.obs_to_tensor(observations)[0]
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(obs)
        expected_mean, expected_log_std, _ = semdice.actor.get_action_dist_params(obs)
    th.testing.assert_close(mean, expected_mean, atol=1e-6, rtol=0)
    th.testing.assert_close(log_std, expected_log_std, atol=1e-6, rtol=0)
    np.testing.assert_allclose(
        _deterministic_actions(model, observations), _deterministic_actions(semdice, observations), atol=1e-6, rtol=0
    )


def _assert_same_state(module: nn.Module, other: nn.Module) -> None:
    state, other_state = module.state_dict(), other.state_dict()
    assert state.keys() == other_state.keys()
    for key in state:
        th.testing.assert_close(state[key], other_state[key], atol=0, rtol=0)


def _assert_optimizer_holds(optimizer: th.optim.Optimizer, module: nn.Module) -> None:
    held = {id(parameter) for group in optimizer.param_groups for parameter in group["params"]}
    assert {id(parameter) for parameter in module.parameters()} <= held


@pytest.mark.parametrize("source", ["instance", "zip"])
def test_sac_gets_semdice_actor_exactly(semdice, semdice_zip, source):
    observations = _sample(semdice.observation_space)
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    critic_before = {key: value.clone() for key, value in model.critic.state_dict().items()}
    assert not np.allclose(_deterministic_actions(model, observations), _deterministic_actions(semdice, observations))

    assert init_from_semdice(model, semdice if source == "instance" else semdice_zip) is model

    _assert_same_sac_actor(model, semdice, observations)
    assert model.policy.actor is model.actor
    _assert_optimizer_holds(model.actor.optimizer, model.actor)
    assert model.target_entropy == -1.0
    # Without copy_critic the critic is left as it was.
    for key, value in model.critic.state_dict().items():
        th.testing.assert_close(value, critic_before[key], atol=0, rtol=0)


@pytest.mark.parametrize("algo", [TD3, DDPG])
def test_td3_gets_semdice_mean_path(semdice, algo):
    observations = _sample(semdice.observation_space)
    model = algo("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    assert not np.allclose(_deterministic_actions(model, observations), _deterministic_actions(semdice, observations))

    init_from_semdice(model, semdice)

    np.testing.assert_allclose(
        _deterministic_actions(model, observations), _deterministic_actions(semdice, observations), atol=1e-6, rtol=0
    )
    _assert_same_state(model.actor_target, model.actor)
    _assert_optimizer_holds(model.actor.optimizer, model.actor)


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_copy_critic_copies_hidden_layers_only(semdice, algo):
    model = algo("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    fresh_outputs = [q_net[-1].weight.detach().clone() for q_net in model.critic.q_networks]

    init_from_semdice(model, semdice, copy_critic=True)

    # SEMDICE's one default head fills both of SAC's.
    assert (len(model.critic.q_networks), semdice.critic.n_critics) == (2, 1)
    for index, (q_net, fresh) in enumerate(zip(model.critic.q_networks, fresh_outputs, strict=True)):
        source = semdice.critic.q_network_state_dict(index % semdice.critic.n_critics)
        hidden = [i for i, layer in enumerate(q_net) if isinstance(layer, nn.Linear)][:-1]
        assert len(hidden) == 2
        for i in hidden:
            for key, value in q_net[i].state_dict().items():
                th.testing.assert_close(value, source[f"{i}.{key}"], atol=0, rtol=0)
        th.testing.assert_close(q_net[-1].weight, fresh, atol=0, rtol=0)
        assert not th.allclose(q_net[-1].weight, source[f"{len(q_net) - 1}.weight"])
    _assert_same_state(model.critic_target, model.critic)
    _assert_optimizer_holds(model.critic.optimizer, model.critic)


def _pendulum_with_unit_actions() -> gym.Env:
    return RescaleAction(gym.make("Pendulum-v1"), np.float32(-1.0), np.float32(1.0))


OTHER_CRITIC = {"pi": SMALL_ARCH, "qf": [64]}
MISMATCHES = {
    "observation space": (lambda: SAC("MlpPolicy", "MountainCarContinuous-v0", policy_kwargs=small()), False),
    "action space": (lambda: SAC("MlpPolicy", _pendulum_with_unit_actions(), policy_kwargs=small()), False),
    "TD3's default net_arch": (lambda: TD3("MlpPolicy", "Pendulum-v1"), False),
    "activation": (lambda: SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(activation_fn=nn.Tanh)), False),
    "gSDE": (lambda: SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), use_sde=True), False),
    "critic net_arch": (lambda: SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": OTHER_CRITIC}), True),
}
MESSAGES = {
    "observation space": r"observation spaces differ \(the pre-trained SEMDICE model has Box\(.*\(3,\).*\(2,\)",
    "action space": r"action spaces differ \(the pre-trained SEMDICE model has Box\(-2\.0, 2\.0.*Box\(-1\.0, 1\.0",
    "TD3's default net_arch": r"net_arch differs: SEMDICE's is \[32, 32\], the TD3 model's \[400, 300\]\. "
    r"Pass policy_kwargs=dict\(net_arch=\[32, 32\]\)",
    "activation": r"activation_fn differs: SEMDICE's is ReLU, the SAC model's Tanh\. "
    r"Pass policy_kwargs=dict\(activation_fn=ReLU\)",
    "gSDE": r"use_sde differs: SEMDICE's is False, the SAC model's True\. Pass use_sde=False to SAC",
    "critic net_arch": r"net_arch differs: .*'qf': \[32, 32\].*'qf': \[64\]",
}


@pytest.mark.parametrize("mismatch", MISMATCHES)
def test_mismatches_are_refused_clearly(semdice, mismatch):
    make_model, copy_critic = MISMATCHES[mismatch]
    model = make_model()
    with pytest.raises(ValueError, match=MESSAGES[mismatch]):
        init_from_semdice(model, semdice, copy_critic=copy_critic)


def test_critic_architecture_matters_only_with_copy_critic(semdice):
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": OTHER_CRITIC}, seed=1)
    init_from_semdice(model, semdice)
    _assert_same_sac_actor(model, semdice, _sample(semdice.observation_space))


def test_only_sac_and_td3_are_handed_off(semdice):
    with pytest.raises(ValueError, match="SEMDICE hands off to SAC or TD3"):
        init_from_semdice(PPO("MlpPolicy", "Pendulum-v1"), semdice)
    with pytest.raises(ValueError, match="Unknown algorithm 'ppo'"):
        make_finetune_model("ppo", "Pendulum-v1", semdice)
    assert type(make_finetune_model(DDPG, "Pendulum-v1", semdice, warm_start=False)) is DDPG
    assert type(make_finetune_model(DDPG, "Pendulum-v1", semdice)) is WarmStartDDPG


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_training_continues_after_hand_off(semdice, semdice_zip, algo):
    # The plain hand-off: the warm start's critic warm-up would hold the actor still for longer than this run.
    model = make_finetune_model(
        algo, "Pendulum-v1", semdice_zip, copy_critic=True, seed=0, warm_start=False, **FINETUNE_FAST
    )
    assert model.actor.net_arch == SMALL_ARCH
    _assert_optimizer_holds(model.actor.optimizer, model.actor)
    copied = [parameter.detach().clone() for parameter in model.actor.parameters()]

    model.learn(200)

    assert model.num_timesteps == 200
    # The optimizers moved the copied weights: they hold the live parameters.
    assert all(not th.equal(before, after) for before, after in zip(copied, model.actor.parameters(), strict=True))


def test_hand_off_into_a_trained_model_resets_its_actor_optimizer(semdice):
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1, **FINETUNE_FAST).learn(100)
    assert model.actor.optimizer.state and model.critic.optimizer.state

    init_from_semdice(model, semdice)

    assert not model.actor.optimizer.state
    assert model.critic.optimizer.state
    _assert_same_sac_actor(model, semdice, _sample(semdice.observation_space))


BAD_HAND_OFF_ARGUMENTS = {
    "copy_critic a string": (dict(copy_critic="yes"), TypeError, "copy_critic must be True or False, not 'yes'"),
    "warm_start a dict": (dict(warm_start={"anchor": None}), TypeError, "warm_start must be a WarmStart, True, False"),
    "algo a number": (dict(algo=3), ValueError, "SEMDICE hands off to SAC or TD3 .*, not 3: pass algo='sac'"),
    "algo another class": (dict(algo=PPO), ValueError, "SEMDICE hands off to SAC or TD3 .*, not PPO"),
    "pretrained a number": (dict(pretrained=3), TypeError, "pretrained must be a SEMDICE model or the path of its zip"),
    "env of another domain": (
        dict(env="MountainCarContinuous-v0"),
        ValueError,
        r"observation spaces differ \(the pre-trained SEMDICE model has Box\(.*\(3,\).*, "
        r"the SAC model's environment has Box\(.*\(2,\)",
    ),
    "env with discrete actions": (
        dict(env=gym.make("CartPole-v1")),
        ValueError,
        r"action spaces differ \(the pre-trained SEMDICE model has Box\(-2\.0, 2\.0.*environment has Discrete\(2\)",
    ),
}


@pytest.mark.parametrize("case", BAD_HAND_OFF_ARGUMENTS)
def test_hand_off_arguments_are_checked_before_a_model_is_built(semdice, case, monkeypatch):
    overrides, error, message = BAD_HAND_OFF_ARGUMENTS[case]
    arguments = {"algo": "sac", "env": "Pendulum-v1", "pretrained": semdice, **overrides}

    def no_model(*args, **kwargs):
        raise AssertionError("a model was built")

    monkeypatch.setattr(SAC, "_setup_model", no_model)
    with pytest.raises(error, match=message):
        make_finetune_model(**arguments)


def test_init_from_semdice_checks_copy_critic(semdice):
    with pytest.raises(TypeError, match="copy_critic must be True or False, not 1"):
        init_from_semdice(SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small()), semdice, copy_critic=1)


def test_policy_kwargs_that_break_the_copy_are_refused(semdice):
    with pytest.raises(ValueError, match=r"net_arch differs: SEMDICE's is \[32, 32\], the SAC model's \[64\]"):
        make_finetune_model("sac", "Pendulum-v1", semdice, policy_kwargs={"net_arch": [64]})


FIX = "Fine-tune from the zip that SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."


def test_missing_or_foreign_zip(tmp_path):
    missing = tmp_path / "missing"
    with pytest.raises(FileNotFoundError, match=r"No SEMDICE model at .*missing") as raised:
        load_semdice(missing)
    # The file, with and without ".zip", and what to pass instead.
    assert str(missing) in str(raised.value) and f"{missing}.zip" in str(raised.value)
    assert str(raised.value).endswith(FIX)
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small()).save(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match=r"sac\.zip holds a model saved by SAC, not SEMDICE") as raised:
        load_semdice(tmp_path / "sac.zip")
    assert str(raised.value).endswith(FIX)
    with pytest.raises(SystemExit, match=rf"error: No SEMDICE model at .*missing\.zip.*{re.escape(FIX)}"):
        main(["--pretrained", str(tmp_path / "missing.zip"), "--env", "Pendulum-v1"])


def test_dict_observations(tmp_path):
    import shimmy  # noqa: F401  (registers the dm_control/... ids)

    env = gym.make("dm_control/walker-walk-v0")
    semdice = SEMDICE("MultiInputPolicy", env, policy_kwargs=small(state_net_arch=[32]), seed=0, **FINETUNE_FAST).learn(
        100
    )
    observations = _sample(env.observation_space)
    # SB3's own Dict extractor flattens each entry with nn.Flatten, which breaks on walker's scalar height.
    message = r"features_extractor_class differs: SEMDICE's is FlattenDictExtractor, the SAC model's CombinedExtractor"
    with pytest.raises(ValueError, match=message):
        init_from_semdice(SAC("MultiInputPolicy", env, policy_kwargs=small()), semdice)

    model = make_finetune_model("sac", env, semdice, seed=1, **FINETUNE_FAST)

    assert isinstance(model.actor.features_extractor, FlattenDictExtractor)
    _assert_same_sac_actor(model, semdice, observations)
    model.learn(100)


def test_fixed_actor_std_is_handed_to_sac_exactly_and_sac_then_learns_it(tmp_path):
    semdice = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=small(actor_std=0.2), seed=0, **FINETUNE_FAST).learn(
        150
    )
    semdice.save(tmp_path / "fixed_std.zip")
    model = make_finetune_model(
        "sac", "Pendulum-v1", tmp_path / "fixed_std.zip", seed=0, warm_start=False, **FINETUNE_FAST
    )
    observations = _sample(semdice.observation_space)
    _assert_same_sac_actor(model, semdice, observations)
    assert model.actor.log_std.weight.requires_grad
    model.learn(120)
    assert not th.allclose(model.actor.log_std.bias, th.full_like(model.actor.log_std.bias, np.log(0.2)))


# The warm start. Critic warm-up, anchor and matching off unless a test is about them.
BARE = dict(critic_warmup_steps=0, anchor=None, match_exploration=False)


def _warm_model(semdice, algo, warm_start: WarmStart, **kwargs):
    return make_finetune_model(
        algo, "Pendulum-v1", semdice, seed=0, warm_start=warm_start, **{**FINETUNE_FAST, **kwargs}
    )


def _forbid_uniform_sampling(model, monkeypatch):
    def uniform(*args, **kwargs):
        raise AssertionError("a warm-up action came from the action space's sampler")

    monkeypatch.setattr(model.action_space, "sample", uniform)


def _buffer(model):
    size = model.replay_buffer.size()
    return model.replay_buffer.observations[:size, 0], model.replay_buffer.actions[:size, 0]


def test_warm_up_actions_come_from_the_pretrained_td3_mean_plus_noise(semdice, monkeypatch):
    model = _warm_model(semdice, "td3", WarmStart(**BARE))
    _forbid_uniform_sampling(model, monkeypatch)
    model.learn(FINETUNE_FAST["learning_starts"])
    observations, actions = _buffer(model)
    np.testing.assert_allclose(actions, _deterministic_actions(semdice, observations) / 2.0, atol=1e-6, rtol=0)

    noise = NormalActionNoise(np.zeros(1), np.full(1, 0.1))
    noisy = _warm_model(semdice, "td3", WarmStart(**BARE), action_noise=noise)
    noisy.learn(FINETUNE_FAST["learning_starts"])
    observations, actions = _buffer(noisy)
    offsets = actions - _deterministic_actions(semdice, observations) / 2.0
    assert 0.05 < offsets.std() < 0.2


def test_warm_up_actions_are_sampled_from_the_pretrained_sac_actor(monkeypatch):
    # A fixed std of 0.01: the pre-trained policy's samples lie close to its mean, uniform ones would not.
    semdice = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=small(actor_std=0.01), seed=0, **FINETUNE_FAST)
    model = _warm_model(semdice, "sac", WarmStart(**BARE))
    _forbid_uniform_sampling(model, monkeypatch)
    model.learn(FINETUNE_FAST["learning_starts"])
    observations, actions = _buffer(model)
    offsets = actions - _deterministic_actions(semdice, observations) / 2.0
    assert np.abs(offsets).max() < 0.05 and offsets.std() > 0

    plain = make_finetune_model("sac", "Pendulum-v1", semdice, seed=0, warm_start=False, **FINETUNE_FAST)
    _forbid_uniform_sampling(plain, monkeypatch)
    with pytest.raises(AssertionError, match="action space's sampler"):
        plain.learn(10)


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_actor_is_bit_identical_through_the_critic_only_phase(semdice, algo):
    critic_steps = 30
    warm_start = WarmStart(critic_warmup_steps=critic_steps, anchor=None)
    model = _warm_model(semdice, algo, warm_start)
    actor = {key: value.clone() for key, value in model.actor.state_dict().items()}
    critic = {key: value.clone() for key, value in model.critic.state_dict().items()}

    model.learn(FINETUNE_FAST["learning_starts"] + critic_steps)

    assert model._n_updates == critic_steps and model.warm_start_phase == "critic_only"
    assert model.logger.name_to_value["train/phase"] == "critic_only"
    assert all(th.equal(value, model.actor.state_dict()[key]) for key, value in actor.items())
    assert not all(th.equal(value, model.critic.state_dict()[key]) for key, value in critic.items())
    if algo == "sac":
        assert model.log_ent_coef.item() == pytest.approx(np.log(warm_start.initial_ent_coef))
        assert model.ent_coef_optimizer is not None and not hasattr(model, "ent_coef_tensor")
    model.learn(5, reset_num_timesteps=False)
    assert not all(th.equal(value, model.actor.state_dict()[key]) for key, value in actor.items())
    assert model.warm_start_phase == "free"


def test_anchor_weight_and_actor_learning_rate_follow_their_schedules():
    warm_start = WarmStart(anchor="mean", anchor_weight=2.0, anchor_steps=4, actor_lr_ramp_steps=4)
    assert [warm_start.anchor_weight_at(update) for update in range(6)] == [2.0, 1.5, 1.0, 0.5, 0.0, 0.0]
    assert [warm_start.actor_lr_scale_at(update) for update in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert WarmStart(anchor=None).anchor_weight_at(0) == 0.0


@pytest.mark.parametrize("algo, anchor", [("sac", "mean"), ("sac", "kl"), ("td3", "mean")])
def test_anchor_is_applied_logged_and_decays(semdice, algo, anchor):
    warm_start = WarmStart(
        critic_warmup_steps=0, anchor=anchor, anchor_weight=2.0, anchor_steps=40, actor_lr_ramp_steps=8
    )
    model = _warm_model(semdice, algo, warm_start, learning_rate=1e-2)
    model.learn(FINETUNE_FAST["learning_starts"] + 10)
    values = model.logger.name_to_value
    assert model._actor_updates == (10 if algo == "sac" else 5)
    assert values["train/anchor_weight"] == warm_start.anchor_weight_at(model._actor_updates - 1)
    assert values["train/anchor_distance"] > 0 and values["train/phase"] == "transition"
    scale = warm_start.actor_lr_scale_at(model._actor_updates - 1)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-2 * scale)

    model.learn(100, reset_num_timesteps=False)
    assert model.logger.name_to_value["train/anchor_weight"] == 0.0 and model.warm_start_phase == "free"


def test_anchor_keeps_the_actor_closer_to_the_pretrained_one(semdice):
    def distance_after_training(anchor_weight: float) -> float:
        anchor = "mean" if anchor_weight > 0 else None
        warm_start = WarmStart(critic_warmup_steps=0, anchor=anchor, anchor_weight=anchor_weight, anchor_steps=1000)
        model = _warm_model(semdice, "sac", warm_start, learning_rate=1e-2)
        model.learn(FINETUNE_FAST["learning_starts"] + 60)
        return model.logger.name_to_value["train/anchor_distance"]

    assert distance_after_training(100.0) < 0.5 * distance_after_training(0.0)


def _critic_preferring(actions_of):
    """A critic whose Q-networks value an action by minus its squared distance to ``actions_of(observations)``."""

    def critic(observations, actions):
        value = -((actions - actions_of(observations)) ** 2).sum(dim=-1, keepdim=True)
        return value, value + 1.0

    return critic


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_q_filter_anchors_exactly_the_states_where_the_critic_prefers_the_pretrained_action(semdice, algo):
    warm_start = WarmStart(critic_warmup_steps=0, anchor="mean", q_filter=True, anchor_steps=1000)
    model = _warm_model(semdice, algo, warm_start, learning_rate=1e-2)
    model.learn(FINETUNE_FAST["learning_starts"] + 40)
    kept = model.logger.name_to_value["train/anchor_kept_fraction"]
    assert 0.0 <= kept <= 1.0

    observations = model._replay_observations(64)
    with th.no_grad():
        pretrained = model.pretrained_actor(observations, deterministic=True)
        own = model._greedy_actions(model.actor, observations)
    assert (own - pretrained).abs().sum(dim=-1).min() > 0
    model.critic = _critic_preferring(lambda obs: pretrained)
    assert th.equal(model._anchored_states(observations), th.ones(64))
    model.critic = _critic_preferring(lambda obs: own)
    assert th.equal(model._anchored_states(observations), th.zeros(64))
    # Half the states each way: the mask follows the critic state by state.
    half = th.cat([pretrained[:32], own[32:]])
    model.critic = _critic_preferring(lambda obs: half)
    assert th.equal(model._anchored_states(observations), th.cat([th.ones(32), th.zeros(32)]))
    assert model.logger.name_to_value["train/anchor_kept_fraction"] == 0.5


def test_q_filter_that_anchors_no_state_leaves_the_actor_as_without_an_anchor(semdice):
    def actor_after_training(warm_start: WarmStart, prefer_own: bool) -> dict:
        model = _warm_model(semdice, "sac", warm_start, learning_rate=1e-2)
        if prefer_own:
            # Every state's own action valued above the pre-trained one: the filter anchors none of them.
            model._anchored_states = lambda observations: th.zeros(len(observations))
        model.learn(FINETUNE_FAST["learning_starts"] + 30)
        return model.actor.state_dict()

    anchored = dict(critic_warmup_steps=0, anchor="mean", anchor_weight=100.0, anchor_steps=1000)
    filtered = actor_after_training(WarmStart(**anchored, q_filter=True), prefer_own=True)
    free = actor_after_training(WarmStart(**{**anchored, "anchor": None}), prefer_own=False)
    held = actor_after_training(WarmStart(**anchored), prefer_own=False)
    assert all(th.allclose(filtered[key], free[key], atol=1e-6) for key in free)
    assert not all(th.allclose(held[key], free[key], atol=1e-6) for key in free)


@pytest.mark.parametrize("prior_action", [0.95, -0.95], ids=["good prior", "bad prior"])
def test_the_default_hand_off_keeps_a_good_prior_and_overrules_a_bad_one(prior_action):
    # A prior that pushes right earns the most on MoveRightEnv, one that pushes left the least.
    model = make_finetune_model(
        "sac",
        MoveRightEnv(),
        constant_prior(prior_action),
        learning_starts=100,
        batch_size=64,
        learning_rate=3e-3,
        seed=0,
    )
    assert model.warm_start == WarmStart()
    states = np.linspace(-1, 1, 9, dtype=np.float32).reshape(-1, 1)
    # Through the critic's warm-up the actor is the prior; within 1 200 updates after it, it pushes right either way.
    model.learn(model.warm_start.critic_warmup_steps)
    np.testing.assert_allclose(model.predict(states, deterministic=True)[0], prior_action, atol=0.05)
    model.learn(1_200, reset_num_timesteps=False)
    assert (model.predict(states, deterministic=True)[0] > 0.5).all()


@pytest.mark.parametrize("algo, warm_class, base", [("sac", WarmStartSAC, SAC), ("td3", WarmStartTD3, TD3)])
def test_saved_warm_start_model_loads_with_the_base_class(semdice, tmp_path, algo, warm_class, base):
    model = _warm_model(semdice, algo, WarmStart(critic_warmup_steps=10))
    assert type(model) is warm_class
    model.learn(FINETUNE_FAST["learning_starts"] + 20)
    model.save(tmp_path / "model.zip")

    loaded = base.load(tmp_path / "model.zip")

    assert type(loaded) is base
    assert not {"warm_start", "pretrained_actor", "_actor_updates"} & set(vars(loaded))
    observations = _sample(semdice.observation_space)
    np.testing.assert_array_equal(
        _deterministic_actions(loaded, observations), _deterministic_actions(model, observations)
    )
    assert warm_class.load(tmp_path / "model.zip").warm_start is None


@pytest.mark.parametrize("name, saved", [("model.zip", "model.zip"), ("model", "model.zip"), ("m.tar", "m.tar")])
def test_warm_start_model_saves_under_sb3s_name(semdice, tmp_path, name, saved):
    model = _warm_model(semdice, "sac", WarmStart(critic_warmup_steps=10))
    model.save(str(tmp_path / name))
    assert sorted(path.name for path in tmp_path.iterdir()) == [saved]
    buffer = io.BytesIO()
    model.save(buffer)
    assert buffer.getvalue()[:2] == b"PK"


def test_failed_warm_start_save_leaves_the_previous_model(semdice, tmp_path, monkeypatch):
    model = _warm_model(semdice, "td3", WarmStart(critic_warmup_steps=10))
    model.save(tmp_path / "model.zip")
    before = (tmp_path / "model.zip").read_bytes()

    def full_disk(save_path, *args, **kwargs):
        Path(save_path).write_bytes(b"PK half a zip")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("stable_baselines3.common.base_class.save_to_zip_file", full_disk)
    with pytest.raises(OSError, match="No space left"):
        model.save(tmp_path / "model.zip")
    assert (tmp_path / "model.zip").read_bytes() == before
    assert [path.name for path in tmp_path.iterdir()] == ["model.zip"]
    assert type(TD3.load(tmp_path / "model.zip")) is TD3


BAD_WARM_STARTS = {
    "negative critic steps": (dict(critic_warmup_steps=-1), "critic_warmup_steps must be an int >= 0"),
    "negative anchor steps": (dict(anchor_steps=-5), "anchor_steps must be an int >= 0"),
    "fractional ramp": (dict(actor_lr_ramp_steps=1.5), "actor_lr_ramp_steps must be an int >= 0"),
    "negative weight": (dict(anchor_weight=-0.1), "anchor_weight must be a finite number >= 0"),
    "unknown anchor": (dict(anchor="l2"), "anchor must be one of mean, kl or None"),
    "anchor over no updates": (dict(anchor="mean", anchor_steps=0), "anchor_steps must be > 0 with an anchor"),
    "zero ent_coef": (dict(initial_ent_coef=0.0), "initial_ent_coef must be a finite number > 0"),
    "q-filter without an anchor": (dict(q_filter=True), "q_filter decides where the anchor applies: set anchor="),
    "q-filter not a bool": (dict(anchor="mean", q_filter=1), "q_filter must be True or False"),
}


@pytest.mark.parametrize("case", BAD_WARM_STARTS)
def test_bad_warm_start_parameters_are_refused(case):
    kwargs, message = BAD_WARM_STARTS[case]
    with pytest.raises(ValueError, match=message):
        WarmStart(**kwargs)


def test_warm_start_needing_the_pretrained_model_is_refused_without_it(semdice):
    with pytest.raises(ValueError, match="WarmStart match_exploration needs the pre-trained model"):
        WarmStartSAC("MlpPolicy", "Pendulum-v1", warm_start=WarmStart())
    with pytest.raises(ValueError, match="WarmStart anchor, match_exploration and trial_starts need the pre-trained"):
        WarmStartSAC("MlpPolicy", "Pendulum-v1", warm_start=WarmStart(anchor="mean", trial_starts=1))
    WarmStartSAC("MlpPolicy", "Pendulum-v1", warm_start=WarmStart(match_exploration=False))
    with pytest.raises(ValueError, match="anchor='kl' needs a stochastic actor, not WarmStartTD3's"):
        make_finetune_model("td3", "Pendulum-v1", semdice, warm_start=WarmStart(anchor="kl"))


def test_exploration_matches_the_pretrained_actor(semdice):
    sac = _warm_model(semdice, "sac", WarmStart(critic_warmup_steps=5, anchor=None))
    sac.learn(FINETUNE_FAST["learning_starts"] + 1)
    observations = sac.replay_buffer.sample(2000).observations
    with th.no_grad():
        entropy = -semdice.actor.action_log_prob(observations)[1].mean().item()
    assert sac.target_entropy == pytest.approx(entropy, abs=0.15) and sac.target_entropy != -1.0

    td3 = _warm_model(semdice, "td3", WarmStart(critic_warmup_steps=5, anchor=None))
    td3.learn(FINETUNE_FAST["learning_starts"] + 1)
    with th.no_grad():
        samples = th.stack([semdice.actor(observations) for _ in range(20)])
    np.testing.assert_allclose(td3.action_noise._sigma, samples.std(dim=0).pow(2).mean(dim=0).sqrt().numpy(), rtol=0.15)
