"""
The policy's networks: the Q ensemble gives the losses and gradients of SB3's separate ContinuousCritic heads in
SEMDICE's update and its heads map exactly onto SB3's (and onto SAC's in the hand-off); the actor's fixed std,
its in-place ReLUs, the fused Adam kernels and the training-mode switch.
"""

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn
from torch.nn import functional as F

from sb3_semdice import SEMDICE
from sb3_semdice.finetune import make_finetune_model
from sb3_semdice.semdice.dual import dual_terms, gradient_penalty
from sb3_semdice.semdice.policies import EnsembleCritic, concat_observations
from tests.helpers import ARCH, FAST, TINY, EpisodeMarkerEnv


class LinearExtractor(BaseFeaturesExtractor):
    """An extractor with weights of its own: every network then extracts its own features."""

    def __init__(self, observation_space: spaces.Box):
        super().__init__(observation_space, features_dim=5)
        self.linear = nn.Linear(int(np.prod(observation_space.shape)), 5)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return th.tanh(self.linear(observations))


def _sb3_critic(model: SEMDICE) -> ContinuousCritic:
    """SB3's critic of the model's shape, holding the ensemble's heads (and a copy of its extractor)."""
    critic: EnsembleCritic = model.critic
    sb3_critic = ContinuousCritic(
        model.observation_space,
        model.action_space,
        critic.net_arch,
        copy.deepcopy(critic.features_extractor),
        critic.features_extractor.features_dim,
        activation_fn=type(critic.activation),
        n_critics=critic.n_critics,
        share_features_extractor=critic.share_features_extractor,
    )
    for index, q_network in enumerate(sb3_critic.q_networks):
        q_network.load_state_dict(critic.q_network_state_dict(index))
    return sb3_critic


def _reference_update(model: SEMDICE, critic: ContinuousCritic, replay_data) -> dict[str, th.Tensor]:
    """The losses of one update as before the fusion: SB3's heads one by one, frozen for the actor by requires_grad."""
    alpha, ent_coef = model._temperatures()
    obs, next_obs = replay_data.observations, replay_data.next_observations
    batch_size = replay_data.actions.shape[0]
    density = model._log_density(model.policy.flat_observations(obs))
    p0 = model.initial_state == "p0"
    nu_inputs = [obs, next_obs] + ([replay_data.initial_observations] if p0 else [])
    nu_values = model.nu_net(concat_observations(*nu_inputs)).flatten()
    terms = dual_terms(
        nu=nu_values[:batch_size],
        next_nu=nu_values[batch_size : 2 * batch_size],
        mu=model.mu_net(obs).flatten(),
        not_done=1.0 - replay_data.dones.flatten(),
        log_density=density.log_density,
        alpha=alpha,
        gamma=model.gamma,
        divergence=model.divergence,
        initial_nu=nu_values[2 * batch_size :] if p0 else None,
    )
    dual_loss = terms["dual_loss"]
    for weight, state_function in ((model.nu_grad_penalty, model.nu_net), (model.mu_grad_penalty, model.mu_net)):
        if weight > 0:
            features = state_function.extract_features(obs, state_function.features_extractor)
            dual_loss = dual_loss + weight * gradient_penalty(
                state_function.value_net, features, model.grad_penalty_threshold
            )
    q_target = (terms["mu"] + terms["discounted_next_nu"]).detach().unsqueeze(1)
    q_loss = 0.5 * sum(F.mse_loss(q, q_target) for q in critic(obs, replay_data.actions))
    actions_pi, log_prob = model.actor.action_log_prob(obs)
    critic.requires_grad_(False)
    q_pi = th.min(th.cat(critic(obs, actions_pi), dim=1), dim=1).values
    critic.requires_grad_(True)
    log_w_pi = model.divergence.log_relu_f_prime_inv((q_pi - terms["nu"].detach()) / alpha)
    actor_loss = (ent_coef * log_prob - log_w_pi).mean()
    return {"dual_loss": dual_loss, "q_loss": q_loss, "actor_loss": actor_loss}


def _ensemble_gradients(critic: EnsembleCritic) -> dict[str, th.Tensor]:
    """The ensemble's gradients under the names of SB3's critic parameters."""
    gradients = {f"features_extractor.{name}": p.grad for name, p in critic.features_extractor.named_parameters()}
    for position, layer in enumerate(critic.layers):
        for index in range(critic.n_critics):
            gradients[f"qf{index}.{2 * position}.weight"] = layer.weight.grad[index].t()
            gradients[f"qf{index}.{2 * position}.bias"] = layer.bias.grad[index, 0]
    return gradients


CASES = {
    "one head (the default)": dict(),
    "twin heads": dict(policy_kwargs=dict(n_critics=2)),
    "three heads, p0, penalties, auto temperatures": dict(
        policy_kwargs=dict(n_critics=3),
        initial_state="p0",
        nu_grad_penalty=1.0,
        mu_grad_penalty=0.5,
        grad_penalty_threshold=0.01,
        alpha="auto",
        ent_coef="auto",
    ),
    "extractors with weights": dict(policy_kwargs=dict(features_extractor_class=LinearExtractor)),
    "shared extractor with weights": dict(
        policy_kwargs=dict(features_extractor_class=LinearExtractor, share_features_extractor=True)
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_update_gives_the_losses_and_gradients_of_separate_heads(case):
    kwargs = copy.deepcopy(CASES[case])
    policy_kwargs = {**ARCH, **kwargs.pop("policy_kwargs", {})}
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, **FAST, **kwargs)
    model.learn(60)  # 20 updates: the weights are no longer at their initialisation
    assert model.policy.shares_flat_features == ("extractor" not in case)
    replay_data = model.replay_buffer.sample(32)
    # The same model before the update (its running density scales included).
    reference = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=copy.deepcopy(policy_kwargs), **FAST, **kwargs)
    reference.policy.load_state_dict(model.policy.state_dict())
    for name in ("log_alpha", "log_ent_coef"):
        if getattr(model, name) is not None:
            getattr(reference, name).data.copy_(getattr(model, name))
    sb3_critic = _sb3_critic(reference)

    th.manual_seed(1)
    records = model._update(replay_data)
    th.manual_seed(1)
    expected = _reference_update(reference, sb3_critic, replay_data)

    for name, loss in expected.items():
        th.testing.assert_close(records[name], loss.detach(), rtol=1e-5, atol=1e-6)
        loss.backward()
    gradients = _ensemble_gradients(model.critic)
    for name, parameter in sb3_critic.named_parameters():
        if model.critic.share_features_extractor and name.startswith("features_extractor."):
            continue  # the actor's extractor, compared with the actor's parameters below
        th.testing.assert_close(gradients[name], parameter.grad, rtol=1e-4, atol=1e-6, msg=name)
    for network in ("actor", "nu_net", "mu_net"):
        fused = dict(getattr(model, network).named_parameters())
        for name, parameter in getattr(reference, network).named_parameters():
            if parameter.grad is not None:
                th.testing.assert_close(fused[name].grad, parameter.grad, rtol=1e-4, atol=1e-6, msg=f"{network}.{name}")
    # The check above can fail: the critic's weights moved, so its gradients are not all zero.
    assert max(gradient.abs().max() for gradient in gradients.values() if gradient is not None) > 1e-4


def test_heads_compute_sb3_critics_q_values():
    model = SEMDICE(
        "MultiInputPolicy", EpisodeMarkerEnv(dict_observations=True), policy_kwargs={**ARCH, "n_critics": 2}, **FAST
    )
    sb3_critic = _sb3_critic(model)
    observations = {"marker": th.randn(7, 3), "scalar": th.randn(7, 1)}
    actions = th.rand(7, 2) * 2 - 1
    with th.no_grad():
        fused = model.critic(observations, actions)
        expected = sb3_critic(observations, actions)
    assert fused.shape == (2, 7, 1)
    for head, q_values in zip(fused, expected, strict=True):
        th.testing.assert_close(head, q_values, rtol=1e-6, atol=1e-6)
    assert not th.allclose(fused[0], fused[1])


def test_one_q_head_is_the_default():
    assert SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(ARCH), **FAST).critic.n_critics == 1


@pytest.mark.parametrize("n_critics", [1, 2, 3])
def test_copy_critic_fills_each_sac_head(n_critics):
    semdice = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs={**ARCH, "n_critics": n_critics}, **FAST).learn(50)
    model = make_finetune_model(SAC, "Pendulum-v1", semdice, copy_critic=True, warm_start=False, seed=1)
    # SAC keeps its twin Q whatever SEMDICE used: its targets bootstrap, SEMDICE's do not.
    assert len(model.critic.q_networks) == 2
    for index, q_network in enumerate(model.critic.q_networks):
        source = semdice.critic.q_network_state_dict(index % n_critics)
        for key, value in q_network.state_dict().items():
            if not key.startswith(f"{len(q_network) - 1}."):  # the output layer stays fresh
                th.testing.assert_close(value, source[key], atol=0, rtol=0)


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


def test_adam_steps_with_fused_kernels_unless_told_otherwise():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(ARCH), **FAST)
    for optimizer in (model.actor.optimizer, model.critic.optimizer, model.policy.dual_optimizer):
        assert optimizer.defaults["fused"] is True  # torch >= 2.4, as CI's
    chosen = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs={**ARCH, "optimizer_kwargs": {"foreach": False}}, **FAST)
    assert chosen.critic.optimizer.defaults["foreach"] is False and not chosen.critic.optimizer.defaults["fused"]


class ModeRecordingExtractor(LinearExtractor):
    """An extractor with a ``train`` of its own, which records each mode it is put in."""

    def __init__(self, observation_space: spaces.Box):
        super().__init__(observation_space)
        self.modes: list[bool] = []

    def train(self, mode: bool = True) -> "ModeRecordingExtractor":
        self.modes.append(mode)
        return super().train(mode)


def test_set_training_mode_sets_every_module_as_train_does():
    kwargs = {**ARCH, "features_extractor_class": ModeRecordingExtractor, "share_features_extractor": False}
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=kwargs, **FAST)
    extractors = [module for module in model.policy.modules() if isinstance(module, ModeRecordingExtractor)]
    assert len(extractors) == 4  # the actor's, the critic's, nu's and mu's
    for mode in (False, True, False):
        model.policy.set_training_mode(mode)
        assert all(module.training is mode for module in model.policy.modules())
    assert all(extractor.modes[-3:] == [False, True, False] for extractor in extractors)
    with pytest.raises(ValueError, match="takes a bool"):
        model.policy.set_training_mode("eval")


@pytest.mark.parametrize("use_sde", [False, True])
def test_actor_relus_in_place_give_the_values_and_gradients_of_sb3s(use_sde):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(ARCH), use_sde=use_sde, **FAST)
    model.learn(60)
    relus = [module for module in model.actor.latent_pi if isinstance(module, nn.ReLU)]
    assert len(relus) == 2 and all(relu.inplace for relu in relus)
    sb3_actor = model.policy.make_actor()  # SB3's Actor as SB3 builds it, its ReLUs out of place
    sb3_actor.load_state_dict(model.actor.state_dict())
    assert not any(module.inplace for module in sb3_actor.latent_pi if isinstance(module, nn.ReLU))
    obs = model.replay_buffer.sample(32).observations
    results = []
    for actor in (model.actor, sb3_actor):
        actor.zero_grad()
        th.manual_seed(3)
        if use_sde:
            actor.reset_noise()
        actions, log_prob = actor.action_log_prob(obs)
        (actions.sum() + log_prob.sum()).backward()
        results.append((actions, log_prob, {name: p.grad for name, p in actor.named_parameters() if p.requires_grad}))
    (actions, log_prob, gradients), (sb3_actions, sb3_log_prob, sb3_gradients) = results
    assert th.equal(actions, sb3_actions) and th.equal(log_prob, sb3_log_prob)
    # SEMDICE's fixed actor std freezes the log-std layer, which SB3's actor trains.
    assert all(th.equal(gradients[name], sb3_gradients[name]) for name in gradients)
    assert max(gradient.abs().max() for gradient in gradients.values()) > 0
