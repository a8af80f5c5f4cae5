"""
Malformed arguments, as a new user or a careful tester types them: each gets a clear error (its type, and a
message naming the argument and the fix), and runs that would learn from repeats, or not at all, say so.
"""

import math

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_semdice import SEMDICE
from sb3_semdice.common.torch_layers import FlattenDictExtractor
from sb3_semdice.semdice.arguments import UnsupportedSpaceError
from tests.helpers import MINIMAL, TINY, EpisodeMarkerEnv

ENV = "Pendulum-v1"


def _policy(**policy_kwargs):
    return dict(policy_kwargs={**MINIMAL["policy_kwargs"], **policy_kwargs})


CONSTRUCTOR_CASES = [
    (dict(alpha=math.inf), ValueError, "alpha must be > 0 and finite"),
    (dict(alpha=math.nan), ValueError, "alpha must be > 0 and finite"),
    (dict(alpha="auto_inf"), ValueError, "alpha='auto_inf' is not understood"),
    (dict(alpha=None), TypeError, "alpha must be a positive float"),
    (dict(alpha=True), TypeError, "alpha must be a positive float"),
    (dict(ent_coef=math.inf), ValueError, "ent_coef must be > 0 and finite"),
    (dict(ent_coef=math.nan), ValueError, "ent_coef must be > 0 and finite"),
    (dict(ent_coef=None), TypeError, "ent_coef must be a positive float"),
    (dict(gamma=0.0), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(gamma=1.5), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(gamma=math.nan), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(gamma="0.99"), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(target_divergence=0.0), ValueError, "target_divergence must be > 0"),
    (dict(target_divergence=-0.1), ValueError, "target_divergence must be > 0"),
    (dict(target_divergence=math.inf), ValueError, "target_divergence must be > 0 and finite"),
    (dict(target_divergence="big"), TypeError, "target_divergence must be a float"),
    (dict(knn_k=2.5), TypeError, "knn_k must be an int"),
    (dict(knn_k=True), TypeError, "knn_k must be an int"),
    (dict(knn_k=0), ValueError, "knn_k must be >= 1"),
    (dict(knn_dim=True), ValueError, "knn_dim must be .* a positive int, got True"),
    (dict(knn_dim=3.0), ValueError, "knn_dim must be .* a positive int, got 3.0"),
    (dict(knn_standardize="yes"), TypeError, "knn_standardize must be a bool"),
    (dict(knn_standardize=1), TypeError, "knn_standardize must be a bool"),
    (dict(target_entropy="high"), ValueError, "target_entropy='high' is not understood"),
    (dict(target_entropy=None), TypeError, "target_entropy must be a finite float or 'auto'"),
    (dict(target_entropy=math.nan), TypeError, "target_entropy must be a finite float or 'auto'"),
    (dict(buffer_size=1e6), TypeError, "buffer_size must be an int"),
    (dict(batch_size=32.0), TypeError, "batch_size must be an int"),
    (dict(learning_starts=-1), ValueError, "learning_starts must be >= 0"),
    (_policy(state_net_arch=[]), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(state_net_arch=[8, "8"]), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(state_net_arch=8), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(state_net_arch=[8, 0]), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(actor_std=-1.0), ValueError, "actor_std must be > 0"),
    (_policy(actor_std="0.2"), TypeError, "actor_std must be a positive float"),
    (_policy(actor_std=math.inf), TypeError, "actor_std must be a positive float"),
    (_policy(n_critics=0), ValueError, "n_critics must be an int >= 1"),
    (_policy(n_critics=1.5), ValueError, "n_critics must be an int >= 1"),
    (dict(train_freq=0), ValueError, r"train_freq must be a positive int or \(n, 'step'\|'episode'\).*got 0"),
    (dict(train_freq=(0, "step")), ValueError, r"train_freq must be a positive int.*got \(0, 'step'\)"),
    (dict(train_freq=(1, "epoch")), ValueError, r"train_freq must be a positive int.*got \(1, 'epoch'\)"),
    (dict(train_freq=1.5), ValueError, "train_freq must be a positive int"),
    (dict(gradient_steps=-2), ValueError, "gradient_steps must be >= 1, or -1 .*got -2"),
    (dict(gradient_steps=1.0), TypeError, "gradient_steps must be an int"),
    (dict(knn_shift=-1.0), ValueError, "knn_shift must be > 0 and finite, got -1"),
    (dict(knn_shift=math.nan), ValueError, "knn_shift must be > 0 and finite, got nan"),
    (dict(knn_shift="small"), TypeError, "knn_shift must be a float"),
    (dict(nu_grad_penalty=math.nan), ValueError, "nu_grad_penalty must be finite, got nan"),
    (dict(mu_grad_penalty=-1.0), ValueError, r"mu_grad_penalty must be >= 0 \(0 disables the penalty\)"),
    (dict(mu_grad_penalty=None), TypeError, "mu_grad_penalty must be a float"),
    (dict(grad_penalty_threshold=-0.1), ValueError, "grad_penalty_threshold must be >= 0"),
    (dict(grad_penalty_threshold=math.nan), ValueError, "grad_penalty_threshold must be finite"),
    (dict(min_alpha=math.nan), ValueError, "min_alpha must be > 0 and finite"),
    (dict(min_alpha=0.0), ValueError, "min_alpha must be > 0 and finite"),
    (dict(target_divergence=math.nan), ValueError, "target_divergence must be > 0 and finite"),
    (dict(knn_standardize="no"), TypeError, r"knn_standardize must be a bool \(True or False\), got 'no'"),
    (dict(use_sde="yes"), TypeError, "use_sde must be a bool"),
    (dict(use_sde_at_warmup=None), TypeError, "use_sde_at_warmup must be a bool"),
    (dict(optimize_memory_usage="no"), TypeError, "optimize_memory_usage must be a bool"),
    (dict(learning_starts=True), TypeError, "learning_starts must be an int"),
    (dict(learning_starts=1.5), TypeError, "learning_starts must be an int"),
    (dict(buffer_size=-5), ValueError, "buffer_size must be >= 1"),
    (dict(buffer_size=True), TypeError, "buffer_size must be an int"),
    (dict(batch_size=-32), ValueError, "batch_size must be >= 1"),
    (dict(batch_size=False), TypeError, "batch_size must be an int"),
    (dict(seed="0"), TypeError, "seed must be None or an int"),
    (dict(seed=1.5), TypeError, "seed must be None or an int"),
    (dict(seed=-1), TypeError, "seed must be None or an int"),
    (dict(seed=True), TypeError, "seed must be None or an int"),
    (dict(device="bogus"), ValueError, "device='bogus' is not a torch device"),
    (dict(device=0.5), TypeError, "device must be a str or a torch.device"),
    (dict(learning_rate=math.nan), ValueError, "learning_rate must be >= 0 and finite, got nan"),
    (dict(learning_rate=-1e-4), ValueError, "learning_rate must be >= 0 and finite, got -0.0001"),
    (dict(learning_rate="3e-4"), TypeError, "learning_rate must be a float"),
    (dict(learning_rate=lambda progress: -1.0), ValueError, "learning_rate's schedule .* gave -1.0 at progress_rem"),
    (dict(learning_rate=lambda progress: None), TypeError, "learning_rate's schedule .* gave None"),
    (dict(learning_rate=lambda progress: math.inf), ValueError, "learning_rate's schedule .* gave inf"),
    (dict(sde_sample_freq=-2), ValueError, "sde_sample_freq must be >= -1"),
    (dict(stats_window_size=0), ValueError, "stats_window_size must be >= 1"),
    (dict(verbose="1"), TypeError, "verbose must be an int"),
    (dict(tensorboard_log=3), TypeError, "tensorboard_log must be a folder"),
    (dict(action_noise=0.1), TypeError, "action_noise must be None or an ActionNoise"),
    (dict(policy_kwargs="small"), TypeError, "policy_kwargs must be a dict or None"),
    (dict(replay_buffer_kwargs=["n_envs"]), TypeError, "replay_buffer_kwargs must be a dict or None"),
    (_policy(optimizer_kwargs={"lr": 1e-3}), ValueError, r"must not hold 'lr'.*learning_rate=0.001"),
    (_policy(optimizer_kwargs={"betas": (0.9, 1.5)}), ValueError, r"\['betas'\] must be finite and in \[0, 1\)"),
    (_policy(optimizer_kwargs={"eps": math.nan}), ValueError, r"\['eps'\] must be finite and >= 0, got nan"),
    (_policy(optimizer_kwargs={"weight_decay": -1.0}), ValueError, r"\['weight_decay'\] must be finite and >= 0"),
    (_policy(optimizer_kwargs=[1]), TypeError, r"policy_kwargs\['optimizer_kwargs'\] must be a dict or None"),
    (_policy(net_arch=[-1]), ValueError, r"net_arch must be a list of positive ints .* got \[-1\]"),
    (_policy(net_arch={"pi": [8], "vf": [8]}), ValueError, r"net_arch must be .* under 'pi' and 'qf'"),
    (dict(replay_buffer_kwargs={"foo": 1}), TypeError, r"replay_buffer_kwargs \['foo'\] are not arguments of"),
]


@pytest.mark.parametrize(("kwargs", "error", "message"), CONSTRUCTOR_CASES)
def test_constructor_refuses(kwargs, error, message):
    with pytest.raises(error, match=message):
        SEMDICE("MlpPolicy", ENV, **{**MINIMAL, **kwargs})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(alpha=0.0), "alpha must be > 0"),
        (dict(alpha=-1.0), "alpha must be > 0"),
        (dict(alpha="sometimes"), "alpha='sometimes' is not understood"),
        (dict(ent_coef=-0.1), "ent_coef must be > 0"),
        (dict(f_divergence="hellinger"), "Unknown f_divergence 'hellinger'"),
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


class _DiscreteActionEnv(EpisodeMarkerEnv):
    def __init__(self, action_space: spaces.Space):
        super().__init__()
        self.action_space = action_space


@pytest.mark.parametrize("action_space", [spaces.Discrete(3), spaces.MultiDiscrete([2, 3])])
@pytest.mark.parametrize("init_setup_model", [True, False])
@pytest.mark.parametrize("caught_as", [ValueError, AssertionError, UnsupportedSpaceError])
def test_unsupported_action_spaces_are_refused_in_init(action_space, init_setup_model, caught_as):
    # SB3 raises AssertionError for an unsupported action space: code that catches it catches SEMDICE's too.
    with pytest.raises(caught_as, match=r"continuous \(Box\) action space.*sb3_semdice.tabular"):
        SEMDICE("MlpPolicy", _DiscreteActionEnv(action_space), _init_setup_model=init_setup_model, **MINIMAL)


@pytest.mark.parametrize(
    "action_space", [spaces.Discrete(3), spaces.MultiDiscrete([2, 3])], ids=["discrete", "multi-discrete"]
)
def test_discrete_action_spaces_are_refused(action_space):
    class DiscreteEnv(EpisodeMarkerEnv):
        def __init__(self):
            super().__init__()
            self.action_space = action_space

    with pytest.raises(ValueError, match=r"continuous .Box. action space"):
        SEMDICE("MlpPolicy", DiscreteEnv())


def test_image_observations_with_mlp_policy_are_refused():
    class ImageEnv(EpisodeMarkerEnv):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)

    with pytest.raises(UnsupportedSpaceError, match=r"FlattenExtractor flattens .*images.*CnnPolicy") as raised:
        SEMDICE("MlpPolicy", ImageEnv(), buffer_size=256)
    assert isinstance(raised.value, (ValueError, AssertionError))


def test_dict_image_observations_with_a_flattening_extractor_are_refused():
    class DictImageEnv(EpisodeMarkerEnv):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Dict(
                {"pixels": spaces.Box(0, 255, (32, 32, 3), np.uint8), "state": spaces.Box(-1, 1, (3,))}
            )

    with pytest.raises(UnsupportedSpaceError, match=r"FlattenDictExtractor flattens .*images.*MultiInputPolicy"):
        SEMDICE(
            "MultiInputPolicy",
            DictImageEnv(),
            buffer_size=256,
            policy_kwargs=dict(features_extractor_class=FlattenDictExtractor),
        )


def test_dict_observations_with_mlp_policy_point_to_multi_input_policy():
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        SEMDICE("MlpPolicy", EpisodeMarkerEnv(dict_observations=True))


def test_buffer_smaller_than_a_batch_warns_and_trains():
    # As SAC does: batches are drawn with replacement; the k-NN masks the copies of a state.
    with pytest.warns(UserWarning, match="buffer_size=20 is below batch_size=32.*masked out of its k-NN"):
        model = SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "buffer_size": 20, "learning_starts": 40})
    model.learn(60)
    assert model._n_updates == 20
    assert all(bool(th.isfinite(parameter).all()) for parameter in model.policy.parameters())


def test_zero_gradient_steps_warns_that_nothing_is_trained():
    with pytest.warns(UserWarning, match="gradient_steps=0: learn.. collects transitions but never updates"):
        model = SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "gradient_steps": 0})
    model.learn(70)
    assert model._n_updates == 0 and model.replay_buffer.size() == 70


@pytest.mark.parametrize(
    ("overrides", "error", "message"),
    [
        (dict(tau=0.01), ValueError, "tau=0.01 is refused: SEMDICE has no target network"),
        (dict(knn_k=0), ValueError, "knn_k must be >= 1"),
        (dict(train_freq=0), ValueError, "train_freq must be a positive int"),
        (dict(gradient_steps=-3), ValueError, "gradient_steps must be >= 1, or -1"),
        (dict(learning_rate=math.nan), ValueError, "learning_rate must be >= 0 and finite"),
        (dict(use_sde="yes"), TypeError, "use_sde must be a bool"),
        (dict(knn_shift=math.inf), ValueError, "knn_shift must be > 0 and finite"),
    ],
)
def test_load_overrides_are_checked_before_the_model_is_built(tmp_path, overrides, error, message):
    SEMDICE("MlpPolicy", ENV, **MINIMAL).save(tmp_path / "model")
    with pytest.raises(error, match=message):
        SEMDICE.load(tmp_path / "model", **overrides)


def test_saved_arguments_are_checked_when_loading(tmp_path):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    model.n_steps = 3  # as an edited or foreign zip would hold it
    model.save(tmp_path / "model")
    with pytest.raises(ValueError, match="n_steps=3 is refused: SEMDICE learns from one-step transitions"):
        SEMDICE.load(tmp_path / "model")
    assert SEMDICE.load(tmp_path / "model", n_steps=1).n_steps == 1


def test_n_step_replay_buffers_are_refused():
    with pytest.raises(ValueError, match=r"NStepReplayBuffer.*n steps ahead"):
        SEMDICE("MlpPolicy", "Pendulum-v1", replay_buffer_class=NStepReplayBuffer, **TINY)


def test_small_learning_starts_warns():
    with pytest.warns(UserWarning, match="learning_starts=10 is below batch_size=32"):
        SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "learning_starts": 10})


def test_learn_without_any_update_warns():
    model = SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "learning_starts": 100})
    with pytest.warns(
        UserWarning, match="total_timesteps=50 ends at env step 50, before any update.*learning_starts=100"
    ):
        model.learn(50)
    assert model._n_updates == 0
    # Continued: 50 + 50 steps still stop at learning_starts.
    with pytest.warns(UserWarning, match="ends at env step 100"):
        model.learn(50, reset_num_timesteps=False)


@pytest.mark.parametrize(
    "schedule", [lambda progress: 1e-3 * progress, lambda progress: 1e-3 * (1 - progress)], ids=["decay", "warm-up"]
)
def test_schedules_that_reach_a_rate_of_zero_train(schedule):
    # A rate of 0 at the end of a linear decay (RL Zoo's "lin_...") or the start of a warm-up changes nothing.
    model = SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "learning_rate": schedule})
    model.learn(70)
    assert model._n_updates == 6


@pytest.mark.parametrize(
    ("total_timesteps", "error", "message"),
    [(-5, ValueError, "total_timesteps must be >= 1, got -5"), ("100", TypeError, "total_timesteps must be an int")],
)
def test_learn_refuses_a_budget_that_is_no_number_of_steps(total_timesteps, error, message):
    with pytest.raises(error, match=message):
        SEMDICE("MlpPolicy", ENV, **MINIMAL).learn(total_timesteps)


def test_a_model_without_an_environment_is_refused_naming_the_env():
    with pytest.raises(ValueError, match="SEMDICE needs an environment to learn from: pass env="):
        SEMDICE("MlpPolicy", None, **MINIMAL)
