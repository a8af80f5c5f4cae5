"""
Malformed arguments, as a new user or a careful tester types them: each gets a clear error (its type, and a
message naming the argument and the fix), and runs that would learn from repeats, or not at all, say so.
"""

import math

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_semdice import SEMDICE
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
    (dict(buffer_size=16), ValueError, "buffer_size=16 is smaller than batch_size=32"),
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


class _DiscreteActionEnv(EpisodeMarkerEnv):
    def __init__(self, action_space: spaces.Space):
        super().__init__()
        self.action_space = action_space


@pytest.mark.parametrize("action_space", [spaces.Discrete(3), spaces.MultiDiscrete([2, 3])])
@pytest.mark.parametrize("init_setup_model", [True, False])
def test_unsupported_action_spaces_are_refused_in_init(action_space, init_setup_model):
    with pytest.raises(ValueError, match=r"continuous \(Box\) action space.*sb3_semdice.tabular"):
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

    with pytest.raises(ValueError, match=r"state-based.*images"):
        SEMDICE("MlpPolicy", ImageEnv(), buffer_size=256)


def test_dict_observations_with_mlp_policy_point_to_multi_input_policy():
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        SEMDICE("MlpPolicy", EpisodeMarkerEnv(dict_observations=True))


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
