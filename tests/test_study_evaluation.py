"""The fine-tuning study's evaluations: the same start states every time, on a schedule of the model's steps."""

from __future__ import annotations

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

from sb3_semdice.experiments.callbacks import FixedStartsEvaluation, evaluate_from_fixed_starts
from sb3_semdice.finetune import WarmStart, make_finetune_model
from tests.helpers import MoveRightEnv, constant_prior


def test_an_unchanged_policy_scores_the_same_from_the_same_start_states():
    # MoveRightEnv's start positions are random, and its reward is the action: a policy that pushes harder where it
    # starts further right scores by its start states.
    model = SAC("MlpPolicy", MoveRightEnv(), seed=0, policy_kwargs=dict(net_arch=[8]))
    eval_env = make_vec_env(MoveRightEnv)
    first, second = (evaluate_from_fixed_starts(model, eval_env, episodes=3, seed=7) for _ in range(2))
    other = evaluate_from_fixed_starts(model, eval_env, episodes=3, seed=8)
    assert first == second != other


def test_evaluations_follow_the_models_steps_through_a_trial():
    model = make_finetune_model(
        "sac",
        MoveRightEnv(),
        constant_prior(0.9),
        warm_start=WarmStart(trial_starts=2, trial_steps=20),
        learning_starts=10,
        batch_size=16,
        seed=0,
    )
    evaluations = FixedStartsEvaluation(make_vec_env(MoveRightEnv), episodes=2, every=50, seed=3)
    model.learn(200, callback=evaluations)
    # The trial's 80 steps are the first rollout; its steps reach the callback as SB3's own do.
    assert evaluations.timesteps == [50, 100, 150, 200]
    assert len(evaluations.returns) == 4 and np.isfinite(evaluations.returns).all()
