"""How many evaluation episodes a domain needs (sb3_semdice.experiments.eval_sizing, scripts/size_eval_episodes.py)."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import numpy as np
import pytest

from sb3_semdice.experiments.eval_sizing import episodes_needed

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "size_eval_episodes.py"


def test_episodes_needed_follows_the_standard_error():
    returns = np.array([90.0, 110.0])  # mean 100, sample std sqrt(200)
    # (2 * 14.14 / (0.1 * 100)) ** 2 = 8: at 8 episodes the standard error is 5 % of the mean.
    assert episodes_needed(returns, tolerance=0.1) == 8
    assert episodes_needed(returns, tolerance=0.2) == 2
    assert episodes_needed(np.array([5.0, 5.0])) == 1
    # A quarter of the start states worth ~1000 and the rest ~10, as quadruped's untrained actor scores.
    bimodal = np.array([995.0] * 5 + [10.0] * 15)
    assert episodes_needed(bimodal) > 1000


@pytest.mark.parametrize(
    "returns, tolerance, message",
    [([1.0], 0.1, "at least 2 returns"), ([1.0, 2.0], 0.0, "tolerance must be > 0"), ([-1.0, 1.0], 0.1, "mean")],
)
def test_episodes_needed_refuses_what_it_cannot_size(returns, tolerance, message):
    with pytest.raises(ValueError, match=message):
        episodes_needed(np.array(returns), tolerance)


def test_the_script_measures_each_task_and_writes_its_figure(tmp_path):
    out, figure = tmp_path / "sizing.json", tmp_path / "sizing.png"
    main = runpy.run_path(str(SCRIPT))["main"]
    argv = ["--domains", "walker", "--episodes", "2", "--net-width", "8", "--out", str(out), "--figure", str(figure)]
    results = main(argv)
    assert json.loads(out.read_text()) == results and figure.stat().st_size > 0
    walker = results["domains"]["walker"]
    assert set(walker["actors"]) == {f"{task}/untrained SAC" for task in ("stand", "walk", "run", "flip")}
    assert walker["episodes_needed"] == max(entry["episodes_needed"] for entry in walker["actors"].values())
    assert all(len(entry["returns"]) == 2 for entry in walker["actors"].values())
