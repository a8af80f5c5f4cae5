"""The state entropy of saved pre-trained models: real tiny models measured as the URLB benchmark measures its runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT, CIC
from sb3_semdice.evaluation import SkillPolicy, state_entropy
from sb3_semdice.experiments.defaults import EVAL_SEED_OFFSET
from sb3_semdice.experiments.saved_entropy import (
    SavedEntropySettings,
    markdown_table,
    measure_saved_models,
    saved_model,
    summarise,
)

ROOT = Path(__file__).resolve().parents[1]
ENV = "urlb/walker-pretrain-v0"
STEPS = 120
WIDTH = 16
# Few states and neighbours: one 1000-step walker episode is enough for each measurement.
N_STATES, K = 60, 3


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A SEMDICE, an APT and a CIC model of walker, seed 0, under the fine-tuning study's names."""
    folder = tmp_path_factory.mktemp("pretrained")
    common = dict(learning_starts=100, batch_size=32, buffer_size=STEPS, seed=0)
    semdice_policy = dict(net_arch=[WIDTH, WIDTH], state_net_arch=[WIDTH, WIDTH])
    SEMDICE("MlpPolicy", ENV, policy_kwargs=semdice_policy, **common).learn(STEPS).save(folder / "walker_seed0.zip")
    APT("MlpPolicy", ENV, policy_kwargs=dict(net_arch=[WIDTH, WIDTH]), **common).learn(STEPS).save(
        folder / "walker_apt_seed0.zip"
    )
    cic_policy = dict(net_arch=[WIDTH, WIDTH], encoder_net_arch=[WIDTH])
    CIC("MlpPolicy", ENV, skill_dim=4, policy_kwargs=cic_policy, **common).learn(STEPS).save(
        folder / "walker_cic_seed0.zip"
    )
    return folder


def _settings(folder, **changes):
    return SavedEntropySettings(**{"models": folder, "domains": ("walker",), "seeds": (0,), "n_states": N_STATES,
                                   "k": K, **changes})  # fmt: skip


def test_each_saved_model_is_measured_as_the_benchmark_measures_it(models):
    results = measure_saved_models(_settings(models))
    assert sorted(results) == ["walker/apt/seed0", "walker/cic/seed0", "walker/semdice/seed0"]
    measure = dict(n_states=N_STATES, k=K, seed=EVAL_SEED_OFFSET)
    semdice = SEMDICE.load(models / "walker_seed0.zip", device="cpu")
    assert results["walker/semdice/seed0"] == {"entropy": state_entropy(semdice, ENV, **measure)}
    cic = CIC.load(models / "walker_cic_seed0.zip", device="cpu")
    assert results["walker/cic/seed0"] == {
        "entropy": state_entropy(SkillPolicy(cic), ENV, **measure),
        "entropy_finetuning_skill": state_entropy(SkillPolicy(cic, skill=0.5), ENV, **measure),
    }
    assert set(results["walker/apt/seed0"]) == {"entropy"}


def test_the_benchmarks_names_are_found_too(models, tmp_path):
    (tmp_path / "walker_semdice_seed0.zip").write_bytes((models / "walker_seed0.zip").read_bytes())
    assert saved_model(tmp_path, "walker", "semdice", 0) == tmp_path / "walker_semdice_seed0.zip"
    with pytest.raises(FileNotFoundError, match=r"no walker_apt_seed0\.zip: pre-train it"):
        saved_model(tmp_path, "walker", "apt", 0)


def test_a_missing_model_is_refused_before_any_measurement(models, tmp_path, monkeypatch):
    from sb3_semdice.experiments import saved_entropy

    def no_measurement(*args, **kwargs):
        raise AssertionError("measured although a model is missing")

    monkeypatch.setattr(saved_entropy, "measure_entropy", no_measurement)
    with pytest.raises(FileNotFoundError, match=r"walker_seed1\.zip or walker_semdice_seed1\.zip"):
        measure_saved_models(_settings(models, seeds=(0, 1)))


@pytest.mark.parametrize(
    ("changes", "message"),
    [({"methods": ("semdice", "aps")}, r"unknown methods \['aps'\]"), ({"domains": ("cheetah",)}, "unknown domains"),
     ({"seeds": ()}, "no seeds")],
)  # fmt: skip
def test_bad_settings_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        _settings(Path(), **changes)


def test_semdice_is_above_a_method_only_when_its_lowest_seed_beats_the_others_highest():
    def entropy(value, skill=None):
        return {"entropy": value} if skill is None else {"entropy": value, "entropy_finetuning_skill": skill}

    results = {
        "walker/semdice/seed0": entropy(40.0), "walker/semdice/seed1": entropy(41.0),
        "walker/apt/seed0": entropy(30.0), "walker/apt/seed1": entropy(39.9),
        "walker/cic/seed0": entropy(38.0, 35.0), "walker/cic/seed1": entropy(40.5, 36.0),
    }  # fmt: skip
    summary = summarise(results, _settings(Path(), seeds=(0, 1)))["walker"]
    assert summary["semdice_above"] == {"apt": True, "cic": False, "cic (fine-tuning skill)": True}
    assert summary["figures"]["cic"] == {"seeds": [38.0, 40.5], "mean": 39.25, "std": 1.25}
    table = markdown_table({"walker": summary})
    assert table.splitlines()[0] == "| domain | SEMDICE | APT | CIC | CIC (fine-tuning skill) |"
    assert "39.2 ± 1.2 (38.0, 40.5)" in table


def test_the_script_writes_its_json_and_figure(models, tmp_path):
    out, figure = tmp_path / "entropy.json", tmp_path / "entropy.png"
    command = [sys.executable, str(ROOT / "scripts" / "saved_model_entropy.py"), "--models", str(models)]
    command += ["--domains", "walker", "--seeds", "0", "--methods", "semdice", "apt", "--n-states", str(N_STATES)]
    command += ["--k", str(K), "--out", str(out), "--figure", str(figure)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    data = json.loads(out.read_text())
    assert sorted(data["measurements"]) == ["walker/apt/seed0", "walker/semdice/seed0"]
    assert data["domains"]["walker"]["semdice_above"].keys() == {"apt"}
    assert figure.stat().st_size > 0
    assert "| walker |" in done.stdout

    missing = subprocess.run([*command[:3], str(tmp_path / "none")], capture_output=True, text=True, check=False)
    assert missing.returncode == 2 and "is not a folder" in missing.stderr
