"""APT and CIC through SEMDICE's hand-off: the plain hand-off, the warm start and policy expansion's prior all get the
pre-trained actor (CIC's with its fine-tuning skill fixed), TD3 its mean path, the command line fine-tunes from their
zips, and a zip of any other algorithm is refused."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.policies import BasePolicy

from sb3_semdice.baselines import APT, CIC
from sb3_semdice.finetune import (
    ExpansionSAC,
    WarmStart,
    WarmStartSAC,
    WarmStartTD3,
    check_pretrained,
    init_from_semdice,
    main,
    make_finetune_model,
)
from sb3_semdice.finetune.pretrained import load_pretrained
from sb3_semdice.zoo.cli import main as zoo_main
from sb3_semdice.zoo.exp_manager import SEMDICEExperimentManager
from tests.helpers import FINETUNE_FAST, SMALL_ARCH, small
from tests.test_finetune_cli import ZOO_FINETUNE, record

SKILL_DIM = 4
FIX = "Fine-tune from the zip that SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # Tiny networks gain nothing from threads, and on a shared CPU lose much to contention.
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def apt() -> APT:
    return APT("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=0, **FINETUNE_FAST).learn(150)


@pytest.fixture(scope="module")
def cic() -> CIC:
    policy_kwargs = small(encoder_net_arch=[16])
    return CIC(
        "MlpPolicy", "Pendulum-v1", skill_dim=SKILL_DIM, policy_kwargs=policy_kwargs, seed=0, **FINETUNE_FAST
    ).learn(150)


@pytest.fixture(scope="module")
def baselines(apt, cic) -> dict:
    return {"apt": apt, "cic": cic}


@pytest.fixture(scope="module")
def zips(apt, cic, tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("pretrained")
    for name, model in (("apt", apt), ("cic", cic)):
        model.save(folder / f"{name}.zip")
    return {name: folder / f"{name}.zip" for name in ("apt", "cic")}


def _observations() -> th.Tensor:
    space = gym.make("Pendulum-v1").observation_space
    space.seed(0)
    return th.as_tensor(np.stack([space.sample() for _ in range(500)]))


def _pretrained_actions(model: APT | CIC, observations: th.Tensor, skill: float = 0.5) -> th.Tensor:
    """:return: the pre-trained actor's deterministic (squashed) actions; CIC's under ``skill`` in every dimension"""
    inputs = observations
    if isinstance(model, CIC):
        inputs = th.cat([observations, th.full((len(observations), SKILL_DIM), skill)], dim=1)
    with th.no_grad():
        return model.actor(inputs, deterministic=True)


def _actions(actor: BasePolicy, observations: th.Tensor) -> th.Tensor:
    """:return: the deterministic (squashed) actions of a SAC or TD3 actor"""
    with th.no_grad():
        return actor._predict(observations, deterministic=True)


def _assert_actions(actor: BasePolicy, pretrained: APT | CIC, skill: float = 0.5) -> None:
    observations = _observations()
    # CIC's skill is folded into a bias: the same sums in another order.
    th.testing.assert_close(
        _actions(actor, observations), _pretrained_actions(pretrained, observations, skill), atol=1e-5, rtol=0
    )


@pytest.mark.parametrize("method", ["apt", "cic"])
@pytest.mark.parametrize("source", ["instance", "zip"])
def test_sac_gets_the_pretrained_actor_in_the_plain_hand_off(baselines, zips, method, source):
    pretrained = baselines[method]
    model = make_finetune_model(
        "sac", "Pendulum-v1", pretrained if source == "instance" else zips[method], warm_start=False, seed=1
    )
    assert type(model) is SAC and model.actor.net_arch == SMALL_ARCH
    _assert_actions(model.actor, pretrained)
    # The model acts on the task's observations: predict gives the pre-trained deterministic actions, unscaled.
    observations = _observations().numpy()
    expected = pretrained.policy.unscale_action(_pretrained_actions(pretrained, th.as_tensor(observations)).numpy())
    np.testing.assert_allclose(model.predict(observations, deterministic=True)[0], expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("method", ["apt", "cic"])
def test_the_warm_start_sees_the_actor_it_starts_from(baselines, method):
    pretrained = baselines[method]
    model = make_finetune_model("sac", "Pendulum-v1", pretrained, seed=1, **FINETUNE_FAST)
    assert isinstance(model, WarmStartSAC)
    _assert_actions(model.actor, pretrained)
    _assert_actions(model.pretrained_actor, pretrained)
    # The anchor's reference is the model's own start: no distance to it yet.
    assert model._distance_to_pretrained(_observations(), "mean").max().item() < 1e-10


def test_a_cic_skill_is_fixed_where_the_model_is_made(cic, zips):
    model = make_finetune_model("sac", "Pendulum-v1", zips["cic"], skill=0.2, seed=1, **FINETUNE_FAST)
    _assert_actions(model.actor, cic, skill=0.2)
    _assert_actions(model.pretrained_actor, cic, skill=0.2)
    observations = _observations()
    assert not th.allclose(_actions(model.actor, observations), _pretrained_actions(cic, observations), atol=1e-3)
    fresh = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    _assert_actions(init_from_semdice(fresh, cic, skill=np.full(SKILL_DIM, 0.2)).actor, cic, skill=0.2)


def test_the_trial_tries_the_actor_with_the_fixed_skill(cic):
    warm_start = WarmStart(trial_starts=1, trial_steps=5, critic_warmup_steps=0)
    model = make_finetune_model("sac", "Pendulum-v1", cic, warm_start=warm_start, seed=1, **FINETUNE_FAST)
    model.learn(10)
    assert set(model.trial_returns) == {"pretrained", "fresh"}
    # The pre-trained try comes first: its stored actions are CIC's deterministic ones under the fixed skill.
    buffer = model.replay_buffer
    observations = th.as_tensor(buffer.observations[:5, 0])
    th.testing.assert_close(
        th.as_tensor(buffer.actions[:5, 0]), _pretrained_actions(cic, observations), atol=1e-5, rtol=0
    )


@pytest.mark.parametrize("method", ["apt", "cic"])
@pytest.mark.parametrize("warm_start", [False, True])
def test_td3_gets_the_mean_path(baselines, method, warm_start):
    pretrained = baselines[method]
    model = make_finetune_model("td3", "Pendulum-v1", pretrained, warm_start=warm_start, seed=1, **FINETUNE_FAST)
    assert isinstance(model, WarmStartTD3) == warm_start and isinstance(model, TD3)
    _assert_actions(model.actor, pretrained)
    _assert_actions(model.actor_target, pretrained)
    if warm_start:
        assert model._distance_to_pretrained(_observations(), "mean").max().item() < 1e-10


@pytest.mark.parametrize("method", ["apt", "cic"])
def test_policy_expansions_prior_is_the_pretrained_actor(baselines, zips, method):
    pretrained = baselines[method]
    model = make_finetune_model("sac", "Pendulum-v1", zips[method], warm_start=None, expansion=True, seed=1)
    assert isinstance(model, ExpansionSAC)
    _assert_actions(model.policy.prior, pretrained)


def test_apt_critic_hidden_layers_are_copied_and_cic_critic_is_refused(apt, cic):
    model = make_finetune_model("sac", "Pendulum-v1", apt, copy_critic=True, warm_start=False, seed=1)
    for q_network, source in zip(model.critic.q_networks, apt.critic.q_networks, strict=True):
        th.testing.assert_close(q_network[0].weight, source[0].weight, atol=0, rtol=0)
        assert not th.equal(q_network[-1].weight, source[-1].weight)
    with pytest.raises(ValueError, match=r"CIC's critic sees the skill .*: pass copy_critic=False"):
        make_finetune_model("sac", "Pendulum-v1", cic, copy_critic=True)


def test_skills_and_mismatches_are_refused_naming_the_method(apt, cic):
    with pytest.raises(ValueError, match="skill= fixes the skill of a CIC model's actor; APT models have no skills"):
        make_finetune_model("sac", "Pendulum-v1", apt, skill=0.5)
    with pytest.raises(ValueError, match=r"skill must be a finite float or an array of shape \(4,\)"):
        make_finetune_model("sac", "Pendulum-v1", cic, skill=np.zeros(3))
    with pytest.raises(ValueError, match=r"observation spaces differ \(the pre-trained CIC model has Box"):
        make_finetune_model("sac", "MountainCarContinuous-v0", cic)
    other = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [64]})
    with pytest.raises(ValueError, match=r"net_arch differs: APT's is \[32, 32\], the SAC model's \[64\]"):
        init_from_semdice(other, apt)


@pytest.mark.parametrize("method", ["apt", "cic"])
def test_the_command_line_fine_tunes_from_a_baselines_zip(zips, tmp_path, method, capsys):
    argv = ["--pretrained", str(zips[method]), "--env", "Pendulum-v1", "-n", "60", "--eval-freq", "60"]
    main([*argv, "--eval-episodes", "1", "-params", "learning_starts:50", "batch_size:32", "-f", str(tmp_path)])

    assert "Final evaluation over 1 episodes" in capsys.readouterr().out
    model = SAC.load(tmp_path / "final_model.zip")
    assert model.num_timesteps == 60 and model.actor.net_arch == SMALL_ARCH


def test_zoo_train_warm_starts_from_a_cic_zip(cic, zips, tmp_path, monkeypatch):
    models = record(monkeypatch, SEMDICEExperimentManager, "setup_experiment", lambda results: results[0])
    monkeypatch.chdir(tmp_path)
    zoo_main([*ZOO_FINETUNE, "--pretrained", str(zips["cic"])])

    (model,) = models
    assert isinstance(model, WarmStartSAC) and model.num_timesteps == 80
    # The critic warm-up outlasts the run's 30 updates: the actor is still the one handed over.
    _assert_actions(model.actor, cic)
    _assert_actions(model.pretrained_actor, cic)


def test_one_reader_tells_the_zips_apart_and_refuses_any_other(zips, tmp_path):
    assert {load_pretrained(path).method for path in zips.values()} == {"APT", "CIC"}
    # As SB3's load, without the suffix.
    assert check_pretrained(zips["cic"].with_suffix("")) == str(zips["cic"])
    PPO("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}).save(tmp_path / "ppo.zip")
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}).save(tmp_path / "sac.zip")
    for name, algorithm in (("ppo", "PPO"), ("sac", "SAC")):
        with pytest.raises(ValueError, match=rf"{name}\.zip holds a model saved by {algorithm}, not SEMDICE") as raised:
            make_finetune_model("sac", "Pendulum-v1", tmp_path / f"{name}.zip")
        assert str(raised.value).endswith(FIX)
    with pytest.raises(SystemExit, match=r"error: .*ppo\.zip holds a model saved by PPO, not SEMDICE"):
        main(["--pretrained", str(tmp_path / "ppo.zip"), "--env", "Pendulum-v1"])
    sac = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]})
    with pytest.raises(TypeError, match=r"pretrained must be a SEMDICE model .* or an APT or CIC one, not SAC"):
        make_finetune_model("sac", "Pendulum-v1", sac)
