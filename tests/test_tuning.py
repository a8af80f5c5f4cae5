"""The choice of SEMDICE's defaults (sb3_semdice.experiments.tuning): the selection rule on hand-made results, the
command's seed guard, and one tiny real run of scripts/tune_semdice.py."""

import json
import runpy
from pathlib import Path

import pytest

from sb3_semdice.experiments import tuning

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "tune_semdice.py"


@pytest.fixture(scope="module")
def command():
    """The command's functions (its ``main``, its ``parse_args``)."""
    return runpy.run_path(str(SCRIPT))


def test_seed_spread_is_the_median_std_over_seeds():
    assert tuning.seed_spread([[1.0, 3.0], [0.0, 0.0], [0.0, 10.0]]) == pytest.approx(2**0.5)
    assert tuning.seed_spread([[5.0], [7.0]]) == 1.0  # one seed: no spread to measure


def test_an_arm_that_loses_a_domain_is_not_chosen_for_its_mean():
    finals = {
        "base": {"a": [10.0, 10.0], "b": [10.0, 10.0]},
        "big_gain_one_loss": {"a": [16.0, 16.0], "b": [8.0, 8.0]},  # +6 and -2 spreads: mean +2
        "small_gains": {"a": [11.0, 11.0], "b": [10.5, 10.5]},  # +1 and +0.5: mean +0.75
    }
    table = tuning.scores(finals, {"a": 1.0, "b": 1.0})
    assert table["big_gain_one_loss"]["score"] == pytest.approx(2.0)
    assert not table["big_gain_one_loss"]["eligible"] and table["small_gains"]["eligible"]
    assert tuning.best_arm(table, list(finals)) == "small_gains"
    # The base is always eligible: with no better arm, it stays.
    assert tuning.best_arm(table, ["base", "big_gain_one_loss"]) == "base"


def test_the_reported_seeds_are_refused(command, capsys):
    with pytest.raises(SystemExit):
        command["parse_args"](["--seeds", "100", "2"])
    assert "seeds [2] are the benchmark's reported seeds" in capsys.readouterr().err


def test_arm_settings_reach_semdice():
    settings = {**tuning.BASE, "n_critics": 1}
    assert tuning.arm_name(settings) == "n_critics=1"
    kwargs = tuning.semdice_kwargs(settings)
    assert kwargs["policy_kwargs"] == {"actor_std": tuning.BASE["actor_std"], "n_critics": 1}
    assert "n_critics" not in kwargs and kwargs["ent_coef"] == tuning.BASE["ent_coef"]
    protocol = tuning.TuningProtocol(seeds=[100], domains=["walker"], steps=300, learning_starts=260)
    benchmark = tuning.benchmark_settings(protocol, settings)
    assert benchmark.semdice_kwargs == kwargs and (benchmark.steps, benchmark.learning_starts) == (300, 260)


def test_tuning_runs_end_to_end(command, tmp_path):
    argv = [
        "--steps", "300", "--learning-starts", "260", "--n-states", "100", "--eval-points", "1",
        "--seeds", "100", "--domains", "walker", "--cache", str(tmp_path / "runs.json"),
        "--output", str(tmp_path / "out.json"), "--plot", str(tmp_path / "out.png"), "--no-progress",
    ]  # fmt: skip
    result = command["main"](argv)
    assert result["chosen"] in result["arms"] and result["arms"][result["chosen"]]["eligible"]
    assert {"base", "ent_coef=auto", "n_critics=1", "actor_std=0.2"} <= set(result["arms"])
    assert json.loads((tmp_path / "out.json").read_text()) == result
    assert (tmp_path / "out.png").stat().st_size > 10_000
    # A second call finds every run cached and chooses the same.
    assert command["main"](argv)["chosen"] == result["chosen"]
