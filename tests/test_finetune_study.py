"""The fine-tuning study: IQM and stratified bootstrap, arms and flags, goal checks, one tiny run."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sb3_semdice import SEMDICE
from sb3_semdice.common.aggregate import interquartile_mean, iqm_with_interval, stratified_resamples
from sb3_semdice.experiments import finetuning as study
from sb3_semdice.experiments import finetuning_runs as runs
from sb3_semdice.experiments.finetuning import FinetuneStudyConfig
from sb3_semdice.experiments.finetuning_report import describe_checks, report_study
from sb3_semdice.experiments.finetuning_results import check_goals, normalised_area, run_finetune_study
from sb3_semdice.experiments.grid import load_json
from sb3_semdice.finetune import WarmStart

ROOT = Path(__file__).resolve().parents[1]


# The aggregates, against hand computations.


def test_iqm_of_eight_scores_is_the_mean_of_the_middle_four():
    # Sorted: 1 2 | 3 4 5 6 | 7 100: the outlier and the two lowest go.
    assert interquartile_mean([7.0, 100.0, 3.0, 1.0, 6.0, 2.0, 5.0, 4.0]) == pytest.approx(4.5)
    # A (tasks, seeds) array is pooled: the same eight scores.
    assert interquartile_mean([[7.0, 100.0, 3.0, 1.0], [6.0, 2.0, 5.0, 4.0]]) == pytest.approx(4.5)


def test_iqm_cuts_a_whole_number_of_scores_from_each_end_as_scipy_does():
    # n = 6: int(6 / 4) = 1 from each end; sorted 0 1 | 2 3 10 | ... -> mean of 1 2 3 10.
    assert interquartile_mean([10.0, 0.0, 3.0, 1.0, 2.0, 50.0]) == pytest.approx(4.0)
    # n = 3: nothing is cut, the plain mean.
    assert interquartile_mean([0.0, 1.0, 11.0]) == pytest.approx(4.0)
    stats = pytest.importorskip("scipy.stats")
    scores = np.random.default_rng(0).normal(size=(7, 5))
    np.testing.assert_allclose(interquartile_mean(scores, axis=0), stats.trim_mean(scores, 0.25, axis=0))
    assert interquartile_mean(scores) == pytest.approx(stats.trim_mean(scores, 0.25, axis=None))


def test_iqm_refuses_no_scores():
    with pytest.raises(ValueError, match="at least one score"):
        interquartile_mean([])


def test_bootstrap_of_identical_seeds_has_a_zero_width_interval():
    # Pooled 5 5 5 7 7 7: cut one from each end, mean of 5 5 7 7; every resample is the same.
    iqm, low, high = iqm_with_interval([[5.0, 5.0, 5.0], [7.0, 7.0, 7.0]])
    assert iqm == low == high == pytest.approx(6.0)


def test_bootstrap_interval_holds_the_iqm_is_reproducible_and_follows_its_seed():
    scores = [[100.0, 300.0, 200.0], [10.0, 30.0, 20.0], [1.0, 50.0, 900.0]]
    iqm, low, high = iqm_with_interval(scores)
    assert iqm == pytest.approx(interquartile_mean(scores))
    assert low < iqm < high
    assert iqm_with_interval(scores) == (iqm, low, high)
    assert iqm_with_interval(scores, seed=1)[1:] != (low, high)
    narrower = iqm_with_interval(scores, confidence=0.5)
    assert low < narrower[1] <= narrower[2] < high


def test_stratified_resamples_never_mix_tasks_and_do_resample():
    tasks = [np.array([0.0, 1.0, 2.0]), np.array([100.0, 101.0]), np.array([200.0, 201.0, 202.0, 203.0])]
    resamples = stratified_resamples(tasks, 500, np.random.default_rng(0))
    assert resamples.shape == (500, 9)
    blocks = np.split(resamples, [3, 5], axis=1)
    for block, scores in zip(blocks, tasks, strict=True):
        assert np.isin(block, scores).all()
    # With replacement: some resample repeats a seed of the first task.
    assert any(len(set(row)) < 3 for row in blocks[0])


def test_bootstrap_of_curves_gives_each_evaluation_its_iqm_and_interval():
    # Two tasks, two seeds, three evaluations; the last evaluation's seeds agree.
    curves = [np.array([[0.0, 10.0, 5.0], [0.0, 30.0, 5.0]]), np.array([[1.0, 1.0, 5.0], [1.0, 3.0, 5.0]])]
    iqm, low, high = iqm_with_interval(curves)
    # Pooled per evaluation: 0 0 1 1 -> 0.5; 1 3 10 30 -> 6.5; 5 5 5 5 -> 5.
    np.testing.assert_allclose(iqm, [0.5, 6.5, 5.0])
    assert low[2] == high[2] == 5.0 and low[1] < high[1]


def test_bootstrap_refuses_bad_settings():
    with pytest.raises(ValueError, match="n_resamples must be an int >= 1"):
        iqm_with_interval([[1.0]], n_resamples=0)
    with pytest.raises(ValueError, match="confidence must lie strictly between 0 and 1"):
        iqm_with_interval([[1.0]], confidence=95)
    with pytest.raises(ValueError, match="at least one seed"):
        iqm_with_interval([[1.0], []])
    with pytest.raises(ValueError, match="same shape after the seed axis"):
        iqm_with_interval([np.zeros((2, 3)), np.zeros((2, 4))])


# The arms and the flags.


def test_each_ablation_arm_switches_one_element_of_the_default_warm_start():
    default = WarmStart()
    expected = {
        "warm-policy-warmup": replace(default, policy_warmup=False),
        "warm-critic-warmup": replace(default, critic_warmup_steps=0),
        "warm-match-exploration": replace(default, match_exploration=False),
        "warm-anchor": replace(default, anchor=None),
        "warm+lr-ramp": replace(default, actor_lr_ramp_steps=2000),
    }
    assert study.ABLATION_ARMS == tuple(expected)
    assert {arm: study.arm_warm_start(arm) for arm in study.ABLATION_ARMS} == expected
    assert study.arm_warm_start("warm") == default
    assert study.arm_warm_start("plain") is None and study.arm_warm_start("scratch") is None
    assert study.arm_label("warm-anchor") == "warm start without anchor"
    assert study.arm_label("warm+lr-ramp") == "warm start with lr ramp"


def test_a_cached_run_made_with_another_warm_start_is_redone():
    run = {"warm_start": study.recorded_warm_start("warm")}
    assert runs.is_done({"walker/stand/warm/seed0": run}, "walker", "stand", "warm", 0)
    stale = {"warm_start": {**run["warm_start"], "critic_warmup_steps": 7}}
    assert not runs.is_done({"walker/stand/warm/seed0": stale}, "walker", "stand", "warm", 0)
    assert not runs.is_done({}, "walker", "stand", "warm", 0)
    assert runs.is_done({"walker/stand/plain/seed0": {"warm_start": None}}, "walker", "stand", "plain", 0)


def test_warm_start_flag_replaces_the_defaults_of_every_warm_arm_and_their_cache_entries():
    base = study.parse_warm_start('{"anchor_steps": 20000, "anchor_weight": 2.0}')
    assert base == {"anchor_steps": 20000, "anchor_weight": 2.0}
    assert study.arm_warm_start("warm", base) == WarmStart(anchor_steps=20000, anchor_weight=2.0)
    # An ablation arm's own switch still applies on top of the replaced defaults.
    assert study.arm_warm_start("warm-anchor", base) == WarmStart(anchor=None, anchor_steps=20000, anchor_weight=2.0)
    assert study.arm_warm_start("plain", base) is None
    made_with_defaults = {"walker/walk/warm/seed100": {"warm_start": study.recorded_warm_start("warm")}}
    assert not runs.is_done(made_with_defaults, "walker", "walk", "warm", 100, base)
    assert runs.is_done(made_with_defaults, "walker", "walk", "warm", 100)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{anchor_steps: 3}", "not JSON"),
        ("[1]", "must be a JSON object"),
        ('{"anchor_step": 3}', "unknown fields"),
        ('{"anchor_steps": -3}', "anchor_steps must be an int >= 0"),
    ],
)
def test_warm_start_flag_rejects_what_is_not_a_valid_warm_start(text, message):
    with pytest.raises(ValueError, match=message):
        study.parse_warm_start(text)


def test_eval_episodes_flag_overrides_the_per_domain_defaults():
    assert study.parse_eval_episodes([]) == {"walker": 5, "quadruped": 10}
    assert study.parse_eval_episodes(["quadruped=12", "jaco=2"]) == {"walker": 5, "quadruped": 12, "jaco": 2}


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["walker"], "not domain=episodes"),
        (["cheetah=3"], "not domain=episodes"),
        (["walker=0"], "an int >= 1, e.g. walker=5"),
        (["walker=2.5"], "an int >= 1"),
        (["walker=3", "walker=4"], "walker is given twice"),
    ],
)
def test_eval_episodes_flag_refuses_bad_entries(items, message):
    with pytest.raises(ValueError, match=message):
        study.parse_eval_episodes(items)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--eval-episodes", "walker=x"], "an int >= 1"),
        (["--domains", "jaco", "--ablation-arms"], "--eval-episodes has no entry for jaco: add e.g. jaco=10"),
        (["--finetune-steps", "1000", "--eval-every", "300"], "--eval-every must divide --finetune-steps"),
        (["--ablation-tasks", "walker/jump"], "'walker/jump' is not a domain/task id"),
    ],
)
def test_study_flags_refuse_bad_input(argv, message):
    script = ROOT / "scripts" / "finetune_study.py"
    refused = subprocess.run([sys.executable, str(script), *argv], capture_output=True, text=True, check=False)
    assert refused.returncode == 2
    assert message in refused.stderr


def test_blocks_share_runs_and_the_ablation_block_keeps_warm_as_its_reference():
    main = {"domains": ["walker"], "tasks": ["stand", "run"], "seeds": [0, 1]}
    # The ablations choose the defaults, so by default they run on a tuning seed.
    assert FinetuneStudyConfig(**main).ablation_seeds == [100]
    blocks = study.study_blocks(FinetuneStudyConfig(**main, ablation_seeds=[0]))
    assert blocks["ablation"]["arms"] == ["warm", *study.ABLATION_ARMS]
    assert blocks["ablation"]["tasks"] == [("walker", "stand"), ("walker", "walk")]
    grid = study.grid_runs(blocks)
    # Main: 3 arms x 2 tasks x 2 seeds; ablation: 6 arms x 2 tasks, less warm on walker stand seed 0 (in both).
    assert len(grid) == len(set(grid)) == 12 + 12 - 1
    assert "ablation" not in study.study_blocks(FinetuneStudyConfig(ablation_arms=[]))


# The goal checks, on a hand-made main block.


def _row(task, warm_curve, scratch_final):
    domain, name = task.split("/")
    warm = {"mean": warm_curve[-1], "initial": {"mean": warm_curve[0]}, "curve": warm_curve}
    return {"domain": domain, "task": name, "warm": warm, "scratch": {"mean": scratch_final}}


def test_normalised_area_averages_the_returns_after_step_0_over_each_runs_step_0_return():
    stand = np.array([[200.0, 180.0, 220.0], [100.0, 100.0, 100.0]])  # 0.9, 1.1; 1, 1
    walk = np.array([[50.0, 25.0, 50.0]])  # 0.5, 1
    assert normalised_area([stand, walk]) == pytest.approx((0.9 + 1.1 + 1 + 1 + 0.5 + 1) / 6)


def test_goal_checks_count_the_tasks_run_and_compare_the_intervals():
    main = {
        "arms": ["scratch", "warm"],
        "per_task": [
            _row("walker/stand", [100.0, 95.0, 120.0], 110.0),  # no dip (0.95), pays
            _row("walker/walk", [100.0, 80.0, 150.0], 160.0),  # dips to 0.8, behind scratch
            _row("quadruped/run", [50.0, 40.0, 45.0], 10.0),  # ends below its step 0
        ],
        "aggregate": {
            "warm": {"final": {"iqm": 100.0, "ci": [90.0, 110.0]}, "curve": {"timesteps": [0, 1000, 2000]}},
            "scratch": {"final": {"iqm": 80.0, "ci": [70.0, 89.0]}},
        },
    }
    checks = check_goals(main)
    dip = checks["no_forgetting_dip"]
    assert (dip["passed"], dip["of"], dip["met"]) == (1, 2, False)
    assert dip["tasks"]["walker/walk"] == {"worst_ratio": pytest.approx(0.8), "at_step": 1000, "passed": False}
    pays = checks["it_pays"]
    assert (pays["passed"], pays["of"], pays["required"], pays["met"]) == (1, 3, 3, False)
    assert checks["iqm_above_scratch"]["met"]
    text = describe_checks(checks)
    assert "1 of 2 tasks [missed]; worst ratio walker/stand 0.95 at step 1000, walker/walk 0.80 at step 1000" in text
    assert "1 of 3 tasks (goal: 6 of 8, here 3 of 3) [missed]; not on walker/walk, quadruped/run" in text
    assert "warm 100.0 [90.0, 110.0] vs scratch 80.0 [70.0, 89.0] [met]" in text

    main["aggregate"]["scratch"]["final"]["ci"][1] = 95.0  # the intervals overlap
    assert not check_goals(main)["iqm_above_scratch"]["met"]
    main["arms"] = ["warm"]
    assert check_goals(main)["it_pays"] is None and check_goals(main)["no_forgetting_dip"] is not None


# One real, tiny study.

PRETRAIN_STEPS = 150
WIDTH = 32


@pytest.fixture(scope="module")
def pretrained_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    model = SEMDICE(
        "MlpPolicy", "urlb/walker-pretrain-v0", learning_starts=100, batch_size=32, buffer_size=PRETRAIN_STEPS,
        policy_kwargs=dict(net_arch=[WIDTH, WIDTH], state_net_arch=[WIDTH, WIDTH]), seed=0,
    )  # fmt: skip
    model.learn(PRETRAIN_STEPS).save(folder / "walker_semdice_seed0.zip")
    return folder


def _config(tmp_path, pretrained_dir, **changes):
    settings = {"domains": ["walker"], "tasks": ["stand"], "seeds": [0], "pretrained_dir": pretrained_dir}
    settings.update(pretrain_steps=PRETRAIN_STEPS, finetune_steps=300, eval_every=150, learning_starts=100)
    settings.update(eval_episodes=study.parse_eval_episodes(["walker=1"]), net_width=WIDTH, batch_size=32)
    settings.update(ablation_arms=["warm-anchor"], ablation_tasks=[("walker", "stand")], ablation_seeds=[0])
    settings.update(device="cpu", cache_dir=tmp_path / "cache")
    return FinetuneStudyConfig(**{**settings, **changes})


def _study(config, tmp_path):
    results = run_finetune_study(config, ROOT)
    report_study(results, tmp_path / "study.json", tmp_path / "study.png")
    return results


def test_study_runs_every_arm_reports_and_resumes(tmp_path, pretrained_dir, monkeypatch, capsys):
    config = _config(tmp_path, pretrained_dir)

    def no_pretraining(*args, **kwargs):
        raise AssertionError("the study pre-trained although --pretrained-dir holds the model")

    monkeypatch.setattr(runs, "pretrain", no_pretraining)
    results = _study(config, tmp_path)

    written = json.loads((tmp_path / "study.json").read_text())
    assert written == json.loads(json.dumps(results))
    assert sorted(run["arm"] for run in written["runs"]) == ["plain", "scratch", "warm", "warm-anchor"]
    for run in written["runs"]:
        assert run["timesteps"] == [0, 150, 300] and len(run["returns"]) == 3
        assert run["final_return"] == run["returns"][-1] >= 0  # walker stand rewards lie in [0, 1]
        assert run["warm_start"] == study.recorded_warm_start(run["arm"])
    assert written["warm_starts"]["warm-anchor"]["anchor"] is None
    assert written["config"]["eval_episodes"] == {"walker": 1, "quadruped": 10}
    ablation = {"arms": ["warm", "warm-anchor"], "tasks": ["walker/stand"], "seeds": [0]}
    assert written["config"]["blocks"]["ablation"] == ablation

    main = written["blocks"]["main"]
    warm = next(run for run in written["runs"] if run["arm"] == "warm")
    # One task, one seed: the IQM is that run's return, every resample alike.
    assert main["aggregate"]["warm"]["final"] == {"iqm": warm["final_return"], "ci": [warm["final_return"]] * 2}
    assert main["aggregate"]["warm"]["curve"]["iqm"] == warm["returns"]
    assert main["per_task"][0]["warm"]["initial"] == {"mean": warm["returns"][0], "std": 0.0}
    assert written["checks"]["no_forgetting_dip"]["of"] == 1 and written["checks"]["it_pays"]["of"] == 1
    assert (tmp_path / "study.png").stat().st_size > 10_000

    out = capsys.readouterr().out
    assert "| domain | task | SAC from scratch | plain hand-off | warm start | step 0: scratch / plain / warm |" in out
    assert "| IQM [95 % CI] | 1 tasks x 1 seeds |" in out and "warm start without anchor" in out
    assert "- no forgetting dip (every evaluation >= 0.9 x step 0): " in out and "- it pays (" in out

    # A second call finds every run in the cache and trains nothing.
    def no_training(*args, **kwargs):
        raise AssertionError("a cached run was redone")

    monkeypatch.setattr(runs, "finetune", no_training)
    assert _study(config, tmp_path)["runs"] == results["runs"]
    (folder,) = (tmp_path / "cache").iterdir()
    assert len(load_json(folder / "runs.json")) == 4


def test_the_expansion_arms_fine_tune_through_policy_expansion(tmp_path, pretrained_dir):
    config = _config(tmp_path, pretrained_dir, arms=list(study.EXPANSION_ARMS), ablation_arms=[])
    results = _study(config, tmp_path)
    assert sorted(run["arm"] for run in results["runs"]) == sorted(study.EXPANSION_ARMS)
    for run in results["runs"]:
        assert run["timesteps"] == [0, 150, 300] and run["final_return"] >= 0 and run["warm_start"] is None
    assert study.arm_label("expansion") == "policy expansion"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"pretrain_steps": 100}, f"pass --pretrain-steps {PRETRAIN_STEPS}"),
        ({"net_width": 16}, "hidden layers [32, 32], not --net-width 16's [16, 16]"),
        ({"seeds": [1], "ablation_arms": []}, "has no walker_semdice_seed1.zip"),
    ],
)
def test_study_checks_the_models_of_the_pretraining_benchmark(tmp_path, pretrained_dir, change, message):
    with pytest.raises(SystemExit, match=message.replace("[", r"\[").replace("]", r"\]")):
        _study(_config(tmp_path, pretrained_dir, **change), tmp_path)


def test_a_model_with_semdices_default_networks_is_adopted(tmp_path):
    # The URLB benchmark now builds SEMDICE with its class defaults: its zip records no net_arch.
    models = tmp_path / "models"
    models.mkdir()
    SEMDICE("MlpPolicy", "urlb/walker-pretrain-v0", buffer_size=256, seed=0).save(models / "walker_semdice_seed0.zip")
    config = FinetuneStudyConfig(domains=["walker"], pretrained_dir=models, pretrain_steps=0)
    runs.adopt_pretrained(config, tmp_path / "cache", [("walker", 0)])
    assert study.pretrained_path(tmp_path / "cache", "walker", 0).exists()


def test_a_re_made_model_or_a_changed_default_gets_runs_of_its_own(tmp_path, monkeypatch):
    models = tmp_path / "models"
    models.mkdir()
    model_path = models / "walker_semdice_seed0.zip"
    SEMDICE("MlpPolicy", "urlb/walker-pretrain-v0", buffer_size=256, seed=0).save(model_path)

    def adopting_from(folder):
        return FinetuneStudyConfig(domains=["walker"], pretrained_dir=folder, pretrain_steps=0)

    adopting = adopting_from(models)
    before = runs.run_settings(adopting, [("walker", 0)])
    assert set(before["pretrained_models"]) == {"walker_seed0"}
    # The same models in another folder keep their runs.
    models.rename(tmp_path / "moved")
    assert runs.run_settings(adopting_from(tmp_path / "moved"), [("walker", 0)]) == before
    (tmp_path / "moved").rename(models)
    SEMDICE("MlpPolicy", "urlb/walker-pretrain-v0", buffer_size=256, seed=1).save(model_path)
    assert runs.run_settings(adopting, [("walker", 0)])["pretrained_models"] != before["pretrained_models"]
    with pytest.raises(SystemExit, match=r"has no walker_semdice_seed1\.zip"):
        runs.run_settings(adopting, [("walker", 1)])

    pretraining = FinetuneStudyConfig(domains=["walker"])
    defaults = runs.run_settings(pretraining, [("walker", 0)])["semdice_defaults"]
    assert defaults["SEMDICEPolicy"]["n_critics"] == 1
    monkeypatch.setattr(runs, "semdice_defaults", lambda: {**defaults, "SEMDICE": {"knn_k": 99}})
    assert runs.run_settings(pretraining, [("walker", 0)])["semdice_defaults"] != defaults
