"""
The fine-tuning study: rliable's aggregates and URLB's expert-normalised scores, arms and flags, goal checks, one tiny
run.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from rliable import library as rly
from rliable import metrics

from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT, CIC
from sb3_semdice.envs import TASKS
from sb3_semdice.experiments.expert_scores import EXPERT_RETURNS, expert_normalized, expert_return
from sb3_semdice.experiments.finetuning import config as study
from sb3_semdice.experiments.finetuning import results as finetuning_results
from sb3_semdice.experiments.finetuning import runs
from sb3_semdice.experiments.finetuning.config import FinetuneStudyConfig
from sb3_semdice.experiments.finetuning.default_rule import apply_default_rule
from sb3_semdice.experiments.finetuning.report import (
    arm_colours,
    describe_checks,
    plot_profiles,
    profile_path,
    report_study,
    write_rst,
)
from sb3_semdice.experiments.finetuning.results import (
    Bootstrap,
    arm_aggregate,
    check_goals,
    improvement_probability,
    normalised_area,
    run_finetune_study,
    summarise_block,
)
from sb3_semdice.experiments.grid import load_json
from sb3_semdice.finetune import WarmStart

ROOT = Path(__file__).resolve().parents[1]
# Few resamples: the tests compare with rliable run on the same seed, not with a precise interval.
FEW = Bootstrap(resamples=200, seed=3)


# URLB's expert returns.

DEFAULT = study.DEFAULT_ARM


def test_every_task_has_an_expert_return_and_a_return_is_divided_by_it():
    assert {domain: list(tasks) for domain, tasks in EXPERT_RETURNS.items()} == TASKS
    # The authors' numbers: walker stand 984, quadruped run 888, jaco reach top right 223.
    assert expert_normalized("walker", "stand", 492.0) == pytest.approx(0.5)
    assert expert_normalized("quadruped", "run", 888.0) == pytest.approx(1.0)
    np.testing.assert_allclose(expert_normalized("jaco", "reach_top_right", np.array([22.3, 446.0])), [0.1, 2.0])
    assert expert_return("walker", "flip") == 799.0


@pytest.mark.parametrize(("domain", "task"), [("walker", "jump"), ("cheetah", "run")])
def test_a_task_without_an_expert_return_is_refused(domain, task):
    with pytest.raises(ValueError, match=f"URLB has no expert return for {domain}/{task}; the tasks with one: walker/"):
        expert_normalized(domain, task, 1.0)


# The aggregates are rliable's own.


def _rliable(scores, statistic, bootstrap=FEW):
    """rliable called directly, seeded as the study seeds it."""
    np.random.seed(bootstrap.seed)
    points, intervals = rly.get_interval_estimates(
        {"arm": scores}, statistic, reps=bootstrap.resamples, confidence_interval_size=bootstrap.confidence
    )
    return points["arm"], intervals["arm"]


def test_the_study_bootstraps_as_it_always_has():
    assert asdict(finetuning_results.BOOTSTRAP) == {"resamples": 2000, "confidence": 0.95, "seed": 0}


def test_aggregates_equal_rliables_on_a_small_score_matrix():
    # (seeds, tasks, evaluations): 3 seeds, walker stand and walk, quadruped stand; 2 evaluations.
    curves = np.random.default_rng(0).uniform(0.0, 600.0, size=(3, 3, 2))
    normalized_curves = curves / 1000.0
    scores = normalized_curves[..., -1]
    aggregate = arm_aggregate(curves, normalized_curves, ["walker", "walker", "quadruped"], [0, 100], FEW)

    def iqm_and_gap(values):
        return np.array([metrics.aggregate_iqm(values), metrics.aggregate_optimality_gap(values, 1.0)])

    (iqm, gap), intervals = _rliable(scores, iqm_and_gap)
    normalized = aggregate["expert_normalized"]
    assert normalized["iqm"] == {"value": pytest.approx(iqm), "ci": pytest.approx(intervals[:, 0].tolist())}
    assert normalized["optimality_gap"] == {"value": pytest.approx(gap), "ci": pytest.approx(intervals[:, 1].tolist())}
    # The IQM pools tasks x seeds (9 scores: 2 cut from each end), the gap is 1 - the mean of min(score, 1).
    assert iqm == pytest.approx(np.sort(scores.ravel())[2:7].mean())
    assert gap == pytest.approx(1.0 - scores.mean())
    assert intervals[0, 0] < iqm < intervals[1, 0]

    (walker,), walker_interval = _rliable(scores[:, :2], lambda values: np.array([metrics.aggregate_iqm(values)]))
    assert normalized["domains"]["walker"]["iqm"] == {
        "value": pytest.approx(walker),
        "ci": walker_interval[:, 0].tolist(),
    }
    (final,), final_interval = _rliable(curves[..., -1], lambda values: np.array([metrics.aggregate_iqm(values)]))
    assert aggregate["final"]["iqm"] == {
        "value": pytest.approx(final),
        "ci": pytest.approx(final_interval[:, 0].tolist()),
    }
    per_evaluation, (low, high) = _rliable(
        curves, lambda values: np.array([metrics.aggregate_iqm(values[..., index]) for index in range(2)])
    )
    assert aggregate["curve"] == {
        "timesteps": [0, 100],
        "iqm": pytest.approx(per_evaluation.tolist()),
        "low": pytest.approx(low.tolist()),
        "high": pytest.approx(high.tolist()),
    }
    # The curve in the tables' units: the same IQM of the expert-normalised scores.
    assert aggregate["normalized_curve"]["iqm"] == pytest.approx((per_evaluation / 1000.0).tolist())


def test_the_probability_of_improvement_is_rliables_and_its_interval_follows_the_seed():
    better = np.array([[0.5, 0.3], [0.6, 0.2], [0.7, 0.4]])
    worse = np.array([[0.1, 0.3], [0.2, 0.1]])  # two seeds: the arms' seeds may differ
    improvement = improvement_probability(better, worse, FEW)
    # Task 1: every pair of seeds is better (1.0); task 2: 4.5 of the 6 pairs (0.3 vs 0.3, a tie, counts a half).
    assert improvement["value"] == pytest.approx(metrics.probability_of_improvement(better, worse))
    assert improvement["value"] == pytest.approx((1.0 + 4.5 / 6) / 2)
    np.random.seed(FEW.seed)
    _, intervals = rly.get_interval_estimates(
        {"pair": [better, worse]},
        lambda x, y: np.array([metrics.probability_of_improvement(x, y)]),
        reps=FEW.resamples,
    )
    assert improvement["ci"] == pytest.approx(intervals["pair"][:, 0].tolist())
    assert improvement_probability(better, worse, FEW) == improvement
    assert improvement_probability(better, better, FEW)["value"] == 0.5


def _cache(arms, tasks, seeds, evaluations=3):
    """Synthetic finished runs: each arm's returns rise with its index, each seed's differ."""
    rng = np.random.default_rng(1)
    return {
        study.run_key(domain, task, arm, seed): {
            "returns": (100.0 * (index + 1) + rng.uniform(0, 50, size=evaluations)).tolist(),
            "timesteps": list(range(0, 100 * evaluations, 100)),
        }
        for index, arm in enumerate(arms)
        for domain, task in tasks
        for seed in seeds
    }


def test_a_block_summary_reports_raw_and_expert_normalised_scores_and_keeps_the_global_generator():
    tasks, arms, seeds = [("walker", "stand"), ("quadruped", "jump")], ["scratch", DEFAULT], [0, 1, 2]
    cache = _cache(arms, tasks, seeds)
    np.random.seed(123)
    state = np.random.get_state()[1].copy()
    summary = summarise_block(cache, {"arms": arms, "tasks": tasks, "seeds": seeds}, FEW)
    # rliable draws from numpy's global generator; the summary puts it back as it was.
    np.testing.assert_array_equal(np.random.get_state()[1], state)

    stand = summary["per_task"][0][DEFAULT]
    finals = [cache[study.run_key("walker", "stand", DEFAULT, seed)]["returns"][-1] for seed in seeds]
    assert stand["mean"] == pytest.approx(np.mean(finals))
    assert stand["expert_normalized"] == {
        "mean": pytest.approx(np.mean(finals) / 984.0),
        "std": pytest.approx(np.std(finals) / 984.0),
    }
    assert set(summary["aggregate"][DEFAULT]["expert_normalized"]["domains"]) == {"walker", "quadruped"}
    # The default arm's returns all lie above scratch's.
    assert summary["improvement"] == [{"arm": DEFAULT, "over": "scratch", "value": 1.0, "ci": [1.0, 1.0]}]
    profile = summary["profile"]
    assert profile["thresholds"][0] == 0.0 and len(profile["thresholds"]) == 101
    assert profile["arms"][DEFAULT]["fraction"][0] == 1.0 and profile["arms"][DEFAULT]["fraction"][-1] == 0.0
    assert summarise_block(cache, {"arms": [DEFAULT], "tasks": tasks, "seeds": seeds}, FEW)["improvement"] == []


def test_the_performance_profile_figure_is_written_beside_the_studys(tmp_path):
    tasks, arms, seeds = [("walker", "stand"), ("walker", "walk")], ["scratch", "plain", "warm"], [0, 1]
    summary = summarise_block(_cache(arms, tasks, seeds), {"arms": arms, "tasks": tasks, "seeds": seeds}, FEW)
    figure = tmp_path / "study.png"
    assert profile_path(figure) == tmp_path / "study_profile.png"
    plot_profiles({"blocks": {"main": summary}, "config": {"bootstrap": asdict(FEW)}}, profile_path(figure))
    assert profile_path(figure).stat().st_size > 10_000


def test_the_arms_of_a_study_get_distinct_colours_wherever_they_stand_among_all_arms():
    blocks = {"main": {"arms": ["scratch", "warm-anchor", "apt", "cic"]}, "ablations": {"arms": ["warm", "plain"]}}
    colours = arm_colours({"blocks": blocks})
    assert set(colours) == {"scratch", "warm-anchor", "apt", "cic", "warm", "plain"}
    assert len({to_rgba(colour) for colour in colours.values()}) == len(colours)


# The arms and the flags.


def test_each_ablation_arm_switches_one_element_of_the_warm_arm():
    default = WarmStart(anchor="mean")
    expected = {
        "warm-policy-warmup": replace(default, policy_warmup=False),
        "warm-critic-warmup": replace(default, critic_warmup_steps=0),
        "warm-match-exploration": replace(default, match_exploration=False),
        "warm-anchor": replace(default, anchor=None),
        "warm+lr-ramp": replace(default, actor_lr_ramp_steps=2000),
        "warm+q-filter": replace(default, q_filter=True),
    }
    assert study.ABLATION_ARMS == tuple(expected)
    assert {arm: study.arm_warm_start(arm) for arm in study.ABLATION_ARMS} == expected
    assert study.arm_warm_start("warm") == default
    # Without its anchor, the warm start is WarmStart's defaults: make_finetune_model's, the default arm.
    assert study.arm_warm_start(study.DEFAULT_ARM) == WarmStart()
    assert study.arm_warm_start("plain") is None and study.arm_warm_start("scratch") is None
    assert study.arm_label("warm-anchor") == "SEMDICE, default hand-off"
    assert study.arm_label("warm-critic-warmup") == "warm start without critic warm-up"
    assert study.arm_label("warm+lr-ramp") == "warm start with an actor learning-rate ramp"
    assert study.arm_label("warm+q-filter") == "warm start with the Q-filter"


def test_a_cached_run_made_with_another_warm_start_is_redone():
    run = {"warm_start": study.recorded_warm_start("warm")}
    assert runs.is_done({"walker/stand/warm/seed0": run}, "walker", "stand", "warm", 0)
    stale = {"warm_start": {**run["warm_start"], "critic_warmup_steps": 7}}
    assert not runs.is_done({"walker/stand/warm/seed0": stale}, "walker", "stand", "warm", 0)
    assert not runs.is_done({}, "walker", "stand", "warm", 0)
    assert runs.is_done({"walker/stand/plain/seed0": {"warm_start": None}}, "walker", "stand", "plain", 0)
    assert not runs.is_done({"walker/stand/plain/seed0": run}, "walker", "stand", "plain", 0)
    # A run made before WarmStart had q_filter did what q_filter's default does: kept for warm, redone for the arm
    # that switches it on.
    before_q_filter = {"warm_start": {key: value for key, value in run["warm_start"].items() if key != "q_filter"}}
    assert runs.is_done({"walker/stand/warm/seed0": before_q_filter}, "walker", "stand", "warm", 0)
    filtered = {"walker/stand/warm+q-filter/seed0": before_q_filter}
    assert not runs.is_done(filtered, "walker", "stand", "warm+q-filter", 0)


def test_warm_start_flag_replaces_the_defaults_of_every_warm_arm_and_their_cache_entries():
    base = study.parse_warm_start('{"anchor_steps": 20000, "anchor_weight": 2.0}')
    assert base == {"anchor_steps": 20000, "anchor_weight": 2.0}
    assert study.arm_warm_start("warm", base) == WarmStart(anchor="mean", anchor_steps=20000, anchor_weight=2.0)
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
    assert study.parse_eval_episodes([]) == study.EVAL_EPISODES
    assert study.parse_eval_episodes(["quadruped=12", "jaco=2"]) == {**study.EVAL_EPISODES, "quadruped": 12, "jaco": 2}


def test_a_study_refuses_a_domain_without_episodes_per_evaluation():
    with pytest.raises(ValueError, match=r"--eval-episodes has no entry for jaco, quadruped: add e\.g\. jaco=10"):
        FinetuneStudyConfig(eval_episodes={"walker": 5})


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
    # Main: 4 arms x 2 tasks x 2 seeds; ablation: 7 arms x 2 tasks, less warm and the default arm (an ablation arm
    # too) on walker stand seed 0 (in both).
    assert len(grid) == len(set(grid)) == 16 + 14 - 2
    assert "ablation" not in study.study_blocks(FinetuneStudyConfig(ablation_arms=[]))


# The goal checks, on a hand-made main block.


def test_normalised_area_averages_the_returns_after_step_0_over_each_runs_step_0_return():
    stand = np.array([[200.0, 180.0, 220.0], [100.0, 100.0, 100.0]])  # 0.9, 1.1; 1, 1
    walk = np.array([[50.0, 25.0, 50.0]])  # 0.5, 1
    assert normalised_area([stand, walk]) == pytest.approx((0.9 + 1.1 + 1 + 1 + 0.5 + 1) / 6)
    # A run that starts at 0, or below one step's full reward (jaco's untrained actor), has no ratio: it is left
    # out, not infinite or huge.
    reach = np.array([[0.0, 10.0, 20.0], [10.0, 5.0, 10.0], [1e-4, 20.0, 30.0]])  # -; 0.5, 1; -
    assert normalised_area([reach]) == pytest.approx(0.75)
    assert normalised_area([np.zeros((2, 3))]) is None


def _row(task, **arms):
    """A per-task row: per arm its final mean, std over seeds and step-0 mean."""
    domain, name = task.split("/")
    return {
        "domain": domain,
        "task": name,
        **{
            arm: {"mean": final, "std": std, "initial": {"mean": initial}}
            for arm, (final, std, initial) in arms.items()
        },
    }


def _estimate(value, low, high):
    return {"value": value, "ci": [low, high]}


def _main(default="expansion"):
    """
    Every goal met: the default arm never falls below scratch's mean - std, reaches max(step 0, scratch) on 3 of 4
    tasks (3 needed), has 3 x scratch's IQM with the intervals apart, and on walker overlaps the warm start.
    """
    return {
        "default_arm": default,
        "arms": ["scratch", "warm", default],
        "per_task": [
            _row("walker/stand", scratch=(100.0, 10.0, 90.0), warm=(0, 0, 0), expansion=(120.0, 5.0, 110.0)),
            _row("walker/walk", scratch=(50.0, 20.0, 20.0), warm=(0, 0, 0), expansion=(60.0, 5.0, 55.0)),
            _row("quadruped/stand", scratch=(200.0, 50.0, 200.0), warm=(0, 0, 0), expansion=(160.0, 9.0, 100.0)),
            _row("quadruped/walk", scratch=(80.0, 10.0, 80.0), warm=(0, 0, 0), expansion=(85.0, 9.0, 80.0)),
        ],
        "aggregate": {
            "scratch": {"expert_normalized": {"iqm": _estimate(0.10, 0.08, 0.12), "domains": {}}},
            "warm": {
                "expert_normalized": {
                    "iqm": _estimate(0.2, 0.1, 0.3),
                    "domains": {"walker": {"iqm": _estimate(0.45, 0.35, 0.55)}},
                }
            },
            default: {
                "expert_normalized": {
                    "iqm": _estimate(0.30, 0.25, 0.35),
                    "domains": {"walker": {"iqm": _estimate(0.4, 0.3, 0.5)}},
                }
            },
        },
    }


def test_goal_checks_met_on_a_block_that_meets_them():
    checks = check_goals(_main())
    assert checks["default_arm"] == "expansion"
    assert (checks["never_hurts"]["passed"], checks["never_hurts"]["of"], checks["never_hurts"]["met"]) == (4, 4, True)
    pays = checks["pays"]
    assert (pays["passed"], pays["of"], pays["required"], pays["met"]) == (3, 4, 3, True)
    assert not pays["tasks"]["quadruped/stand"]["passed"]  # 160 < scratch's 200
    worth = checks["worth_it"]
    assert worth["iqm"]["ratio"] == pytest.approx(3.0) and worth["iqm"]["met"] and worth["domain"]["met"]
    assert worth["met"]
    text = describe_checks(checks)
    assert "Goals (the default arm, expansion, on the main block; only the tasks run count):" in text
    assert "- never hurts (expansion's final >= scratch's final - its std over seeds): 4 of 4 tasks [met]" in text
    assert (
        "- pays (final >= max(step 0, scratch's final)): 3 of 4 tasks (goal: 3/4 of the tasks, here 3 of 4) [met]; "
        "not on quadruped/stand"
    ) in text
    assert (
        "expansion 0.300 [0.250, 0.350] vs scratch 0.100 [0.080, 0.120], 3.0x [met]; on walker no worse than warm "
        "(intervals overlap or better): expansion 0.400 [0.300, 0.500] vs warm 0.450 [0.350, 0.550] [met] -> [met]"
    ) in text


def test_goal_checks_missed_on_a_block_that_misses_them():
    main = _main()
    main["per_task"][2]["expansion"]["mean"] = 140.0  # quadruped stand: below 200 - 50
    main["per_task"][3]["expansion"]["mean"] = 75.0  # quadruped walk: below its step 0 and scratch, not below 80 - 10
    checks = check_goals(main)
    assert checks["never_hurts"]["tasks"]["quadruped/stand"] == {
        "final": 140.0,
        "scratch_final": 200.0,
        "scratch_std": 50.0,
        "passed": False,
    }
    assert not checks["never_hurts"]["met"] and not checks["pays"]["met"]
    text = describe_checks(checks)
    assert "3 of 4 tasks [missed]; not on quadruped/stand (140.0 < 200.0 - 50.0)" in text
    assert "2 of 4 tasks (goal: 3/4 of the tasks, here 3 of 4) [missed]; not on quadruped/stand, quadruped/walk" in text

    default = main["aggregate"]["expansion"]["expert_normalized"]
    default["iqm"] = _estimate(0.15, 0.13, 0.17)  # apart from scratch's, but 1.5 x
    assert not check_goals(main)["worth_it"]["iqm"]["met"]
    default["iqm"] = _estimate(0.30, 0.11, 0.40)  # 3 x, but the intervals overlap
    assert not check_goals(main)["worth_it"]["met"]
    default["iqm"] = _estimate(0.30, 0.25, 0.35)
    default["domains"]["walker"]["iqm"] = _estimate(0.2, 0.15, 0.3)  # wholly below the warm start's on walker
    worth = check_goals(main)["worth_it"]
    assert worth["iqm"]["met"] and not worth["domain"]["met"] and not worth["met"]
    assert "vs warm 0.450 [0.350, 0.550] [missed] -> [missed]" in describe_checks(check_goals(main))


def test_goal_checks_say_which_arms_they_need_instead_of_failing():
    main = _main()
    main["arms"] = ["warm", "expansion"]
    checks = check_goals(main)
    assert all(
        checks[name] == {"met": None, "not_checked": "needs the scratch arm"}
        for name in ("never_hurts", "pays", "worth_it")
    )
    assert "- pays: not checked (needs the scratch arm, which did not run)" in describe_checks(checks)
    main["arms"] = ["warm"]
    assert check_goals(main)["never_hurts"]["not_checked"] == "needs the expansion and scratch arms"

    # Without the warm arm, or without walker tasks, only the walker part is left out.
    main["arms"] = ["scratch", "expansion"]
    worth = check_goals(main)["worth_it"]
    assert worth["domain"] == {"name": "walker", "met": None, "not_checked": "needs the warm arm"} and worth["met"]
    assert "on walker not checked (needs the warm arm, which did not run) -> [met]" in describe_checks(
        check_goals(main)
    )
    main["arms"] = ["scratch", "warm", "expansion"]
    main["aggregate"]["expansion"]["expert_normalized"]["domains"] = {}
    assert check_goals(main)["worth_it"]["domain"]["not_checked"] == "needs walker tasks"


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


@pytest.fixture
def few_resamples(monkeypatch):
    """The study's bootstrap with few resamples: these tests check what is reported, not how precisely."""
    monkeypatch.setattr(finetuning_results, "BOOTSTRAP", FEW)


def _study(config, tmp_path):
    results = run_finetune_study(config, ROOT)
    report_study(results, tmp_path / "study.json", tmp_path / "study.png")
    return results


def test_study_runs_every_arm_reports_and_resumes(tmp_path, pretrained_dir, monkeypatch, capsys, few_resamples):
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
    assert written["config"]["eval_episodes"] == {**study.EVAL_EPISODES, "walker": 1}
    assert written["config"]["bootstrap"] == asdict(FEW)
    ablation = {"arms": ["warm", "warm-anchor"], "tasks": ["walker/stand"], "seeds": [0]}
    assert written["config"]["blocks"]["ablation"] == ablation

    main = written["blocks"]["main"]
    default = next(run for run in written["runs"] if run["arm"] == DEFAULT)
    assert main["default_arm"] == DEFAULT == written["checks"]["default_arm"]
    # One task, one seed: the IQM is that run's return, every resample alike.
    final, score = default["final_return"], default["final_return"] / 984.0
    assert main["aggregate"][DEFAULT]["final"] == {"iqm": {"value": final, "ci": [final, final]}}
    assert main["aggregate"][DEFAULT]["expert_normalized"]["iqm"] == {"value": score, "ci": [score, score]}
    assert main["aggregate"][DEFAULT]["curve"]["iqm"] == default["returns"]
    assert main["per_task"][0][DEFAULT]["initial"] == {"mean": default["returns"][0], "std": 0.0}
    assert main["per_task"][0][DEFAULT]["expert_normalized"] == {"mean": score, "std": 0.0}
    assert [(entry["arm"], entry["over"]) for entry in main["improvement"]] == [
        (DEFAULT, "scratch"),
        (DEFAULT, "plain"),
        (DEFAULT, "warm"),
    ]
    assert written["checks"]["never_hurts"]["of"] == 1 and written["checks"]["pays"]["of"] == 1
    assert written["checks"]["worth_it"]["met"] is not None
    assert (tmp_path / "study.png").stat().st_size > 10_000
    assert (tmp_path / "study_profile.png").stat().st_size > 10_000

    out = capsys.readouterr().out
    header = "| domain | task | SAC from scratch | plain hand-off | warm start | SEMDICE, default hand-off |"
    assert header + " step 0: scratch / plain / warm / warm-anchor |" in out
    assert "| IQM [95 % CI] | 1 tasks x 1 seeds |" in out and "SEMDICE, default hand-off" in out
    assert (
        "| IQM [95 % CI] | expert-normalised | " in out and "| optimality gap [95 % CI] | expert-normalised | " in out
    )
    assert f"- never hurts ({DEFAULT}'s final >= " in out and "- pays (" in out and "- worth it (" in out
    assert f"Probability of improvement, P({DEFAULT} > scratch) on the expert-normalised scores: " in out

    # A second call finds every run in the cache and trains nothing.
    def no_training(*args, **kwargs):
        raise AssertionError("a cached run was redone")

    monkeypatch.setattr(runs, "finetune", no_training)
    assert _study(config, tmp_path)["runs"] == results["runs"]
    (folder,) = (tmp_path / "cache").iterdir()
    assert len(load_json(folder / "runs.json")) == 4


def test_the_expansion_arms_fine_tune_through_policy_expansion(tmp_path, pretrained_dir, few_resamples):
    config = _config(tmp_path, pretrained_dir, arms=list(study.EXPANSION_ARMS), ablation_arms=[])
    results = _study(config, tmp_path)
    assert sorted(run["arm"] for run in results["runs"]) == sorted(study.EXPANSION_ARMS)
    for run in results["runs"]:
        assert run["timesteps"] == [0, 150, 300] and run["final_return"] >= 0 and run["warm_start"] is None
    assert study.arm_label("expansion") == "policy expansion"
    # Without the default arm and scratch the goals are not checked, and there is no improvement to measure.
    assert results["checks"]["pays"] == {"met": None, "not_checked": f"needs the {DEFAULT} and scratch arms"}
    assert results["blocks"]["main"]["improvement"] == []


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
    runs.adopt_pretrained(config, tmp_path / "cache", [("walker", 0, "semdice")])
    assert study.pretrained_path(tmp_path / "cache", "walker", 0).exists()


def test_a_re_made_model_or_a_changed_default_gets_runs_of_its_own(tmp_path, monkeypatch):
    models = tmp_path / "models"
    models.mkdir()
    model_path = models / "walker_semdice_seed0.zip"
    SEMDICE("MlpPolicy", "urlb/walker-pretrain-v0", buffer_size=256, seed=0).save(model_path)

    def adopting_from(folder):
        return FinetuneStudyConfig(domains=["walker"], pretrained_dir=folder, pretrain_steps=0)

    adopting = adopting_from(models)
    before = runs.run_settings(adopting, [("walker", 0, "semdice")])
    assert set(before["pretrained_models"]) == {"walker_seed0"}
    # The same models in another folder keep their runs.
    models.rename(tmp_path / "moved")
    assert runs.run_settings(adopting_from(tmp_path / "moved"), [("walker", 0, "semdice")]) == before
    (tmp_path / "moved").rename(models)
    SEMDICE("MlpPolicy", "urlb/walker-pretrain-v0", buffer_size=256, seed=1).save(model_path)
    assert runs.run_settings(adopting, [("walker", 0, "semdice")])["pretrained_models"] != before["pretrained_models"]
    with pytest.raises(SystemExit, match=r"has no walker_semdice_seed1\.zip"):
        runs.run_settings(adopting, [("walker", 1, "semdice")])

    pretraining = FinetuneStudyConfig(domains=["walker"])
    defaults = runs.run_settings(pretraining, [("walker", 0, "semdice")])["semdice_defaults"]
    assert defaults["SEMDICEPolicy"]["n_critics"] == 1
    monkeypatch.setattr(runs, "semdice_defaults", lambda: {**defaults, "SEMDICE": {**defaults["SEMDICE"], "knn_k": 99}})
    assert runs.run_settings(pretraining, [("walker", 0, "semdice")])["semdice_defaults"] != defaults


@pytest.fixture(scope="module")
def every_method_dir(pretrained_dir, tmp_path_factory):
    """The SEMDICE model of ``pretrained_dir`` beside an APT and a CIC model, as the URLB benchmark saves them."""
    folder = tmp_path_factory.mktemp("methods")
    (folder / "walker_semdice_seed0.zip").write_bytes((pretrained_dir / "walker_semdice_seed0.zip").read_bytes())
    common = dict(learning_starts=100, batch_size=32, buffer_size=PRETRAIN_STEPS, seed=0)
    APT("MlpPolicy", "urlb/walker-pretrain-v0", policy_kwargs=dict(net_arch=[WIDTH, WIDTH]), **common).learn(
        PRETRAIN_STEPS
    ).save(folder / "walker_apt_seed0.zip")
    cic_policy = dict(net_arch=[WIDTH, WIDTH], encoder_net_arch=[WIDTH])
    CIC("MlpPolicy", "urlb/walker-pretrain-v0", skill_dim=4, policy_kwargs=cic_policy, **common).learn(
        PRETRAIN_STEPS
    ).save(folder / "walker_cic_seed0.zip")
    return folder


def test_apt_and_cic_arms_fine_tune_their_models_through_the_default_hand_off(
    tmp_path, every_method_dir, few_resamples
):
    config = _config(tmp_path, every_method_dir, arms=["scratch", DEFAULT, "apt", "cic"], ablation_arms=[])
    results = _study(config, tmp_path)
    by_arm = {run["arm"]: run for run in results["runs"]}
    assert sorted(by_arm) == sorted(["scratch", DEFAULT, "apt", "cic"])
    # The same hand-off from each method: the default arm's warm start.
    assert by_arm["apt"]["warm_start"] == by_arm["cic"]["warm_start"] == by_arm[DEFAULT]["warm_start"]
    assert set(results["config"]["pretrained_models"]) == {"walker_seed0", "walker_apt_seed0", "walker_cic_seed0"}
    # Each arm starts from its own actor: their step-0 evaluations differ.
    initial = {arm: run["returns"][0] for arm, run in by_arm.items()}
    assert len({initial[DEFAULT], initial["apt"], initial["cic"]}) == 3
    improvement = results["blocks"]["main"]["improvement"]
    assert [entry["over"] for entry in improvement] == ["scratch", "apt", "cic"]
    assert study.arm_label("cic") == "CIC, default hand-off"
    cache = tmp_path / "cache"
    (folder,) = cache.iterdir()
    assert (folder / "pretrained" / "walker_apt_seed0.zip").exists()
    assert (folder / "pretrained" / "walker_cic_seed0.zip").exists()


def test_an_adopted_apt_or_cic_arm_needs_its_model(tmp_path, pretrained_dir):
    with pytest.raises(SystemExit, match=r"has no walker_cic_seed0\.zip; pre-train it or drop the cic arm"):
        _study(_config(tmp_path, pretrained_dir, arms=["cic"], ablation_arms=[]), tmp_path)


def test_the_study_pre_trains_apt_and_cic_with_semdices_budget(tmp_path, few_resamples):
    config = _config(tmp_path, None, arms=["scratch", "apt"], ablation_arms=[])
    semdice = runs.semdice_defaults()["SEMDICE"]
    for method in ("apt", "cic"):
        kwargs = runs.baseline_config(config, method)
        assert kwargs["learning_starts"] == config.learning_starts and kwargs["buffer_size"] == PRETRAIN_STEPS
        assert kwargs["train_freq"] == semdice["train_freq"] and kwargs["batch_size"] == config.batch_size
        assert kwargs["policy_kwargs"]["net_arch"] == [WIDTH, WIDTH]
    assert runs.baseline_config(config, "cic")["policy_kwargs"]["encoder_net_arch"] == [WIDTH, WIDTH]

    results = _study(config, tmp_path)
    assert set(results["config"]["baseline_pretraining"]) == {"apt", "cic"}
    assert list(results["pretrain_seconds"]) == ["walker/pretrain-apt/seed0"]
    assert "pretrain-apt" in results["seconds_per_1k_steps"]
    (folder,) = (tmp_path / "cache").iterdir()
    assert (folder / "pretrained" / "walker_apt_seed0.zip").exists()
    assert not (folder / "pretrained" / "walker_seed0.zip").exists()
    apt = next(run for run in results["runs"] if run["arm"] == "apt")
    assert apt["warm_start"] == study.recorded_warm_start(DEFAULT)


def test_the_data_arms_hand_on_each_pre_trainings_relabelled_buffer(tmp_path, few_resamples, monkeypatch, capsys):
    # A short offline warm-up: the arms' settings are the study's, their sizes this test's.
    monkeypatch.setattr(study, "DATA_HANDOFF", study.PriorData(prior_fraction=0.5, offline_updates=20))
    arms = ["scratch", "warm-anchor", "semdice+data", "data", "offline", "semdice+data-warmup"]
    config = _config(tmp_path, None, arms=arms, ablation_arms=[])
    results = _study(config, tmp_path)
    (folder,) = (tmp_path / "cache").iterdir()
    assert (folder / "pretrained" / "walker_seed0_replay_buffer.pkl").exists()
    by_arm = {run["arm"]: run for run in results["runs"]}
    assert by_arm["semdice+data"]["prior_data"] == {"prior_fraction": 0.5, "offline_updates": 20}
    assert by_arm["semdice+data-warmup"]["prior_data"]["offline_updates"] == 0
    assert by_arm["data"]["warm_start"] is None and by_arm["semdice+data"]["warm_start"] is not None
    # Step 0: the pre-trained actor, or SAC's own fresh one; the offline arm is evaluated where the others are.
    assert by_arm["semdice+data"]["returns"][0] == by_arm["warm-anchor"]["returns"][0]
    assert by_arm["data"]["returns"][0] == by_arm["offline"]["returns"][0] == by_arm["scratch"]["returns"][0]
    assert by_arm["offline"]["timesteps"] == by_arm["scratch"]["timesteps"] == [0, 150, 300]
    assert set(results["coverage"]) == {"walker_seed0"} and math.isfinite(results["coverage"]["walker_seed0"])
    rule = apply_default_rule(results["blocks"]["main"], ["warm-anchor", "semdice+data", "data"], "warm-anchor")
    assert rule["default"] in ("warm-anchor", "semdice+data", "data")
    assert set(rule["arms"]) == {"warm-anchor", "semdice+data", "data"}
    # A data arm whose run was made with other prior-data settings is redone.
    cache = load_json(folder / "runs.json")
    stale = {**cache["walker/stand/semdice+data/seed0"], "prior_data": {"prior_fraction": 0.5, "offline_updates": 9}}
    assert not runs.is_done({"walker/stand/semdice+data/seed0": stale}, "walker", "stand", "semdice+data", 0)
    write_rst({**results, "default_rule": rule}, tmp_path / "tables" / "tuning.inc")
    tables = (tmp_path / "tables" / "tuning.inc").read_text()
    assert ".. list-table::" in tables and "SEMDICE data alone, offline" in tables
    assert "Coverage of the data arms' buffers" in tables and "walker_seed0" in tables
    assert (
        "**The rule for the default**" in tables
        and f"The default {'stays' if rule['default'] == 'warm-anchor' else 'becomes'}" in tables
    )


def test_keywords_added_after_the_cached_runs_leave_their_configuration_while_at_their_defaults():
    from sb3_semdice.experiments import defaults
    from sb3_semdice.semdice.policies import SEMDICEPolicy

    configuration = defaults.semdice_defaults()
    for cls, neutral in (("SEMDICE", SEMDICE), ("SEMDICEPolicy", SEMDICEPolicy)):
        for name, value in defaults.NEUTRAL_ADDITIONS[cls].items():
            # Left out only while the class default is the value that does what the cached runs did.
            assert defaults.class_defaults(neutral)[name] == value, name
            assert name not in configuration[cls]
    assert configuration["SEMDICE"]["alpha"] == 0.5 and "knn_k" in configuration["SEMDICE"]
