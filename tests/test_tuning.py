"""scripts/tune_semdice.py: the selection rule on hand-made results, its seed guard, and one tiny real run."""

import json

import pytest
from script_modules import load_script


@pytest.fixture(scope="module")
def tune():
    return load_script("tune_semdice")


def test_seed_spread_is_the_median_std_over_seeds(tune):
    assert tune.seed_spread([[1.0, 3.0], [0.0, 0.0], [0.0, 10.0]]) == pytest.approx(2**0.5)
    assert tune.seed_spread([[5.0], [7.0]]) == 1.0  # one seed: no spread to measure


def test_an_arm_that_loses_a_domain_is_not_chosen_for_its_mean(tune):
    finals = {
        "base": {"a": [10.0, 10.0], "b": [10.0, 10.0]},
        "big_gain_one_loss": {"a": [16.0, 16.0], "b": [8.0, 8.0]},  # +6 and -2 spreads: mean +2
        "small_gains": {"a": [11.0, 11.0], "b": [10.5, 10.5]},  # +1 and +0.5: mean +0.75
    }
    table = tune.scores(finals, {"a": 1.0, "b": 1.0})
    assert table["big_gain_one_loss"]["score"] == pytest.approx(2.0)
    assert not table["big_gain_one_loss"]["eligible"] and table["small_gains"]["eligible"]
    assert tune.best_arm(table, list(finals)) == "small_gains"
    # The base is always eligible: with no better arm, it stays.
    assert tune.best_arm(table, ["base", "big_gain_one_loss"]) == "base"


def test_the_reported_seeds_are_refused(tune, capsys):
    with pytest.raises(SystemExit):
        tune.parse_args(["--seeds", "100", "2"])
    assert "seeds [2] are the benchmark's reported seeds" in capsys.readouterr().err


def test_arm_settings_reach_semdice(tune):
    settings = {**tune.BASE, "n_critics": 1}
    assert tune.arm_name(settings) == "n_critics=1"
    kwargs = tune.semdice_kwargs(settings)
    assert kwargs["policy_kwargs"] == {"actor_std": tune.BASE["actor_std"], "n_critics": 1}
    assert "n_critics" not in kwargs and kwargs["ent_coef"] == tune.BASE["ent_coef"]


def test_tuning_runs_end_to_end(tune, tmp_path):
    argv = [
        "--steps", "300", "--learning-starts", "260", "--n-states", "100", "--eval-points", "1",
        "--seeds", "100", "--domains", "walker", "--cache", str(tmp_path / "runs.json"),
        "--output", str(tmp_path / "out.json"), "--plot", str(tmp_path / "out.png"), "--no-progress",
    ]  # fmt: skip
    result = tune.main(argv)
    assert result["chosen"] in result["arms"] and result["arms"][result["chosen"]]["eligible"]
    assert {"base", "ent_coef=auto", "n_critics=1", "actor_std=0.2"} <= set(result["arms"])
    assert json.loads((tmp_path / "out.json").read_text())["chosen"] == result["chosen"]
    assert (tmp_path / "out.png").stat().st_size > 10_000
    # A second call finds every run cached and chooses the same.
    assert tune.main(argv)["chosen"] == result["chosen"]
