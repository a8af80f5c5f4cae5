"""The warm start's tuning: the score on hand-made curves, the seed guard, and one tiny real tuning."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_semdice import SEMDICE
from sb3_semdice.experiments.finetuning import tuning as tune
from sb3_semdice.experiments.finetuning.config import add_budget_arguments, budget_from_flags

ROOT = Path(__file__).resolve().parents[1]


def test_score_is_the_area_under_the_curve_normalised_by_the_step0_return():
    runs = [
        {"task": "stand", "returns": [200.0, 180.0, 220.0]},  # 0.9, 1.1
        {"task": "walk", "returns": [100.0, 50.0, 100.0]},  # 0.5, 1.0
    ]
    curves = tune.normalised_curves(runs)
    assert curves == {"stand": [[1.0, 0.9, 1.1]], "walk": [[1.0, 0.5, 1.0]]}
    assert tune.score(curves) == pytest.approx({"score": 0.875, "worst": 0.5, "final": 1.05})


def test_every_variant_states_the_fields_it_tunes():
    # A variant's runs must not change meaning when WarmStart's defaults change.
    assert all(set(tune.BASE) <= set(variant) for variant in tune.VARIANTS.values())
    assert len({json.dumps(variant, sort_keys=True) for variant in tune.VARIANTS.values()}) == len(tune.VARIANTS)


def test_the_reported_seeds_are_refused():
    with pytest.raises(ValueError, match=r"seeds \[2\] are the fine-tuning study's reported seeds"):
        tune.check_tuning_seeds([100, 2])
    script = ROOT / "scripts" / "tune_warm_start.py"
    argv = ["--seeds", "100", "2", "--pretrained-dir", "models"]
    refused = subprocess.run([sys.executable, str(script), *argv], capture_output=True, text=True, check=False)
    assert refused.returncode == 2
    assert "seeds [2] are the fine-tuning study's reported seeds" in refused.stderr


def test_a_tiny_tuning_runs_each_variant_through_the_study_and_chooses_the_best(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    model = SEMDICE(
        "MlpPolicy", "urlb/walker-pretrain-v0", learning_starts=100, batch_size=16, buffer_size=150,
        policy_kwargs=dict(net_arch=[16, 16], state_net_arch=[16, 16]), seed=100,
    )  # fmt: skip
    model.learn(150).save(models / "walker_semdice_seed100.zip")
    study_args = [
        "--pretrain-steps",
        "150",
        "--finetune-steps",
        "200",
        "--eval-every",
        "100",
        "--learning-starts",
        "50",
    ]
    study_args += ["--eval-episodes", "walker=1", "--net-width", "16", "--batch-size", "16", "--device", "cpu"]
    budget_flags = argparse.ArgumentParser()
    add_budget_arguments(budget_flags)
    budget = budget_from_flags(budget_flags.parse_args(study_args))
    cache = tmp_path / "cache"
    configs = {name: tune.variant_config(name, [100], models, cache, 1, budget) for name in ("base", "anchor20k")}
    output, figure = tmp_path / "tuning.json", tmp_path / "tuning.png"
    result = tune.tune_warm_start(configs, [100], study_args, cache, output, figure, ROOT)

    assert json.loads((tmp_path / "tuning.json").read_text()) == json.loads(json.dumps(result))
    assert (tmp_path / "tuning.png").stat().st_size > 0
    assert set(result["variants"]) == {"base", "anchor20k"}
    for name, variant in result["variants"].items():
        assert variant["warm_start"]["anchor_steps"] == tune.VARIANTS[name]["anchor_steps"]
        assert set(variant["normalised_returns"]) == set(tune.TASKS)
        assert all(
            curve[0] == 1.0 and len(curve) == 3 for curves in variant["normalised_returns"].values() for curve in curves
        )
    assert result["chosen"] == max(result["variants"], key=lambda name: result["variants"][name]["score"])
