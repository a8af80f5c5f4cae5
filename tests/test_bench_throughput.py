"""The throughput benchmark (sb3_semdice.experiments.throughput), and scripts/bench_throughput.py at its --quick
sizes: every measurement runs and reports what the throughput page's tables read."""

import json
import runpy
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_semdice.experiments import throughput
from sb3_semdice.experiments.throughput import ThroughputSettings

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_throughput.py"


@pytest.fixture(scope="module")
def main():
    """The command's ``main``."""
    return runpy.run_path(str(SCRIPT))["main"]


def test_quick_run_reports_every_arm_and_writes_its_figures(main, tmp_path):
    out = tmp_path / "throughput.json"
    report = main(["--quick", "--threads", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == report
    assert out.with_suffix(".png").stat().st_size > 0
    assert (tmp_path / "throughput_curve.png").stat().st_size > 0

    (row,) = report["results"]
    expected_distinct = throughput.expected_distinct_fraction(32, throughput.PREFILL_BATCHES * 32)
    assert row["distinct_fraction"] == pytest.approx(expected_distinct)
    assert set(row["steps_per_second"]) == {"SAC", "SEMDICE", throughput.TWIN_Q_HEADS}
    rounds = report["config"]["rounds"]
    for prefix in ("", "twin_q_heads_"):
        per_round = row[f"{prefix}ratio_per_round"]
        assert len(per_round) == rounds and all(ratio > 0 for ratio in per_round)
    name = throughput.TWIN_Q_HEADS
    assert row["twin_q_heads_ratio"] == pytest.approx(
        row["median_steps_per_second"][name] / row["median_steps_per_second"]["SAC"]
    )

    curve = report["cost_curve"]
    assert [point["batch_size"] for point in curve["vs_batch_size"]] == report["config"]["curve_batch_sizes"]
    assert [point["obs_size"] for point in curve["vs_observation_size"]] == report["config"]["curve_obs_sizes"]
    (breakdown,) = report["breakdown"]
    steps = breakdown["semdice_steps_ms"]
    assert set(steps) == {*throughput.UPDATE_STEPS.values(), throughput.OPTIMIZER_STEPS, throughput.REST}
    assert all(steps[label] > 0 for label in (*throughput.UPDATE_STEPS.values(), throughput.OPTIMIZER_STEPS))
    assert sum(steps.values()) == pytest.approx(breakdown["semdice_ms_per_update"])
    assert breakdown["sac_ms_per_update"] > 0
    assert (tmp_path / "throughput_breakdown.png").stat().st_size > 0
    for memory in report["memory"]:
        assert memory["ratio"]["store_initial_observations_false"] == pytest.approx(1.0, abs=1e-3)
        assert memory["ratio"]["full"] <= 1.01


def test_expected_distinct_fraction_matches_sampling():
    rng = np.random.default_rng(0)
    drawn = [len(set(rng.integers(0, 2048, size=256))) / 256 for _ in range(2000)]
    assert throughput.expected_distinct_fraction(256, 2048) == pytest.approx(float(np.mean(drawn)), abs=2e-3)
    expected = throughput.expected_distinct_fraction(1024, throughput.PREFILL_BATCHES * 1024)
    assert expected == pytest.approx(0.94, abs=0.01)


def test_twin_q_heads_arm_differs_from_the_default_only_in_its_head_count():
    default = throughput.policy_kwargs("SEMDICE", 16)
    twin_heads = throughput.policy_kwargs(throughput.TWIN_Q_HEADS, 16)
    assert twin_heads == {**default, "n_critics": 2}
    assert "state_net_arch" not in throughput.policy_kwargs("SAC", 16)


def test_a_cuda_device_without_cuda_is_refused_by_name(main, capsys):
    if th.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit):
        main(["--quick", "--device", "cuda"])
    assert "--device cuda" in capsys.readouterr().err


def test_timing_the_update_steps_leaves_the_model_as_it_was():
    model = throughput.build_filled("SEMDICE", obs_size=3, hidden=8, batch_size=16, seed=0, device="cpu")
    totals: dict = {}
    with throughput.timed_update_steps(model, totals):
        model.train(gradient_steps=2, batch_size=16)
    assert set(totals) == {*throughput.UPDATE_STEPS.values(), throughput.OPTIMIZER_STEPS}
    shadowed = [name for name in throughput.UPDATE_STEPS if name in vars(model)]
    shadowed += ["step" for optimizer in model._named_optimizers().values() if "step" in vars(optimizer)]
    assert shadowed == []
    counted = dict(totals)
    model.train(gradient_steps=1, batch_size=16)
    assert totals == counted  # no longer counting


def test_breakdown_alternates_sac_and_semdice_in_rounds(monkeypatch):
    timed = []
    updates_per_second = throughput.updates_per_second

    def recording(model, batch_size, updates):
        timed.append((type(model).__name__, updates))
        return updates_per_second(model, batch_size, updates)

    monkeypatch.setattr(throughput, "updates_per_second", recording)
    settings = ThroughputSettings(
        **{
            **throughput.QUICK,
            "batch_sizes": [16],
            "curve_batch_obs_size": 3,
            "hidden": 8,
            "curve_rounds": 3,
            "curve_updates": 2,
            "seed": 0,
            "device": "cpu",
            "prefill_batches": throughput.PREFILL_BATCHES,
        }
    )
    (row,) = throughput.measure_breakdown(settings)
    assert timed == [("SAC", 2), ("SEMDICE", 2)] * 3
    assert row["updates"] == 6 and row["sac_ms_per_update"] > 0
