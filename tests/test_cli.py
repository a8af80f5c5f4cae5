"""How both command lines end on an error: a user's mistake in one line that names the flag or file, a bug with its
traceback; and the tuning's database connections are closed when it ends."""

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import optuna
import pytest
import sqlalchemy

from sb3_semdice.finetune import main as finetune_main
from sb3_semdice.finetune.errors import module_file, one_line_mistakes, raised_by_a_check
from sb3_semdice.finetune.hyperparams import check_n_timesteps, parse_settings
from sb3_semdice.zoo import main as zoo_main
from tests.helpers import ROOT, pretrained_semdice

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable"}
SEMDICE_TINY = [
    "--algo", "semdice", "--env", "Pendulum-v1", "--num-threads", "1", "--eval-freq", "-1",
    "--hyperparams", "learning_starts:20", "batch_size:16", "policy_kwargs:dict(net_arch=[8],state_net_arch=[8])",
]  # fmt: skip


@pytest.fixture(scope="module")
def semdice_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pretrained") / "semdice.zip"
    pretrained_semdice().save(path)
    return path


@pytest.fixture
def bad_conf(tmp_path) -> Path:
    path = tmp_path / "bad.yml"
    path.write_text('Pendulum-v1:\n  n_timesteps: "abc"\n')
    return path


def _finetune_error(semdice_zip: Path, *flags: str) -> str:
    with pytest.raises(SystemExit) as raised:
        finetune_main(["--pretrained", str(semdice_zip), "--env", "Pendulum-v1", "--device", "cpu", *flags])
    assert raised.value.code != 0
    return str(raised.value)


# Pendulum without its time limit: its episodes never end.
UNBOUNDED_PENDULUM = "tests/UnboundedPendulum-v0"
if UNBOUNDED_PENDULUM not in gym.registry:
    gym.register(UNBOUNDED_PENDULUM, entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv")

FINETUNE_MISTAKES = {
    "setting without a colon": (
        ["-params", "learning_rate=1e-4"],
        "error: -params/--hyperparams takes KEY:VALUE settings, e.g. learning_rate:1e-4, not 'learning_rate=1e-4'.",
    ),
    "setting that is no Python": (
        ["-params", "ent_coef:auto"],
        "error: -params/--hyperparams ent_coef:auto: the value",
    ),
    "no evaluations": (["--eval-freq", "0"], "error: --eval-freq must be >= 1, got 0."),
    "no evaluation episodes": (["--eval-episodes", "-1"], "error: --eval-episodes must be >= 1, got -1."),
    "no steps": (["-n", "0"], "error: -n/--n-timesteps must be >= 1, got 0."),
    "negative seed": (["--seed", "-3"], "error: --seed must be in [0, 2**32 - 1000)"),
    "negative noise": (["--action-noise", "-0.1"], "error: --action-noise must be a finite std >= 0, got -0.1."),
    "unknown env": (["--env", "NoSuchEnv-v0"], "error: --env NoSuchEnv-v0: Environment `NoSuchEnv` doesn't exist."),
    "unknown module": (["--env", "no_such_module:Pendulum-v1"], "error: --env no_such_module:Pendulum-v1: No module"),
    "env without a time limit": (
        ["--env", UNBOUNDED_PENDULUM],
        f"error: --env {UNBOUNDED_PENDULUM} has no time limit, so an evaluation episode might never end",
    ),
    "steps that are no number": (
        ["-params", "n_timesteps:'abc'"],
        "error: n_timesteps must be a whole number of env steps > 0, got 'abc' in -params/--hyperparams.",
    ),
    "unknown setting": (
        ["-params", "learning_rate:1e-4", "unknown_setting:1"],
        "error: SAC has no argument unknown_setting (from -params/--hyperparams)",
    ),
}


@pytest.mark.parametrize("case", FINETUNE_MISTAKES)
def test_finetune_mistakes_name_the_flag(semdice_zip, case):
    flags, message = FINETUNE_MISTAKES[case]
    assert _finetune_error(semdice_zip, *flags).startswith(message)


def test_finetune_names_the_file_of_a_bad_entry(semdice_zip, bad_conf, tmp_path):
    message = _finetune_error(semdice_zip, "-conf", str(bad_conf))
    assert message == f"error: n_timesteps must be a whole number of env steps > 0, got 'abc' in {bad_conf}'s " + (
        "'Pendulum-v1' entry."
    )
    bad_conf.write_text("Pendulum-v1: 5\n")
    assert _finetune_error(semdice_zip, "-conf", str(bad_conf)) == (
        f"error: {bad_conf}'s 'Pendulum-v1' entry must map settings to values, not be 5."
    )
    bad_conf.write_text("Pendulum-v1: [unclosed\n")
    assert _finetune_error(semdice_zip, "-conf", str(bad_conf)).startswith(f"error: {bad_conf} is not a YAML file")
    # The file's own settings are named as the file's.
    bad_conf.write_text("Pendulum-v1:\n  learning_rat: 0.001\n")
    assert _finetune_error(semdice_zip, "-conf", str(bad_conf)).startswith(
        "error: SAC has no argument learning_rat (from bad.yml's 'Pendulum-v1' entry)"
    )


def test_finetune_refuses_a_file_of_another_algorithm(tmp_path):
    from stable_baselines3 import SAC

    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}).save(tmp_path / "sac.zip")
    message = _finetune_error(tmp_path / "sac.zip")
    assert message.startswith(f"error: {tmp_path / 'sac.zip'} holds a model saved by SAC, not SEMDICE")


def test_finetune_bug_keeps_its_traceback(semdice_zip, monkeypatch):
    import sb3_semdice.finetune.cli as cli

    # A call with the wrong arguments inside sb3-semdice: a TypeError that no check raised.
    monkeypatch.setattr(cli, "read_hyperparams", lambda: None)
    with pytest.raises(TypeError, match="takes 0 positional arguments"):
        finetune_main(["--pretrained", str(semdice_zip), "--env", "Pendulum-v1", "-n", "10"])


def _zoo_error(*args: str) -> str:
    with pytest.raises(SystemExit) as raised:
        zoo_main(list(args))
    assert raised.value.code != 0
    return str(raised.value)


ZOO_MISTAKES = {
    "no steps": (["-n", "0"], "-n/--n-timesteps must be >= 1, got 0: leave it out to train for the hyperparameter"),
    "setting without a colon": (
        ["-params", "learning_rate=1e-4"],
        "-params/--hyperparams takes KEY:VALUE settings, e.g. learning_rate:1e-4, not 'learning_rate=1e-4'.",
    ),
    "env setting without a colon": (["--env-kwargs", "x"], "--env-kwargs takes KEY:VALUE settings"),
    "no evaluation episodes": (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0."),
    "steps that are no number": (
        ["-params", "n_timesteps:None"],
        "n_timesteps must be a whole number of env steps > 0, got None in -params/--hyperparams.",
    ),
    "missing conf": (["-conf", "missing.yml"], "-conf missing.yml: no such file"),
    "unknown setting": (["-params", "n_envs:1", "knn:3"], "SEMDICE has no argument knn (from -params/--hyperparams)"),
}


@pytest.mark.parametrize("case", ZOO_MISTAKES)
def test_zoo_mistakes_name_the_flag(tmp_path, monkeypatch, case):
    monkeypatch.chdir(tmp_path)
    flags, message = ZOO_MISTAKES[case]
    assert _zoo_error("train", *SEMDICE_TINY, *flags).startswith(f"semdice-zoo train: error: {message}")
    # Refused before rl_zoo3 made anything.
    assert not (tmp_path / "logs").exists()


def test_zoo_names_the_file_of_a_bad_entry(tmp_path, monkeypatch, bad_conf):
    monkeypatch.chdir(tmp_path)
    message = _zoo_error("train", *SEMDICE_TINY, "-conf", str(bad_conf))
    assert message == (
        f"semdice-zoo train: error: n_timesteps must be a whole number of env steps > 0, got 'abc' in {bad_conf}'s "
        "'Pendulum-v1' entry."
    )


def test_zoo_refuses_to_tune_with_a_buffer_below_the_largest_batch(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    message = _zoo_error("train", *SEMDICE_TINY, "buffer_size:1000", "-n", "40", "-optimize", "--n-trials", "1")
    assert message == (
        "semdice-zoo train: error: -optimize samples batch_size up to 1024, more than buffer_size=1000: pass "
        "--hyperparams buffer_size:1024 (or more)."
    )


def test_zoo_flags_that_need_pretrained(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _zoo_error("train", *SEMDICE_TINY, "--copy-critic") == (
        "semdice-zoo train: error: --copy-critic needs --pretrained PATH."
    )
    assert _zoo_error("train", *SEMDICE_TINY, "--anchor", "kl") == (
        "semdice-zoo train: error: the warm-start flags need --pretrained PATH."
    )


def test_zoo_bug_keeps_its_traceback(tmp_path, monkeypatch):
    import sb3_semdice.zoo.cli as cli

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "with_default_conf", lambda: None)
    with pytest.raises(TypeError, match="takes 0 positional arguments"):
        zoo_main(["train", *SEMDICE_TINY, "-n", "10"])


@pytest.mark.parametrize(
    "program, patch",
    [
        ("sb3_semdice.finetune.cli", "read_hyperparams"),
        ("sb3_semdice.zoo.cli", "with_default_conf"),
    ],
)
def test_a_bug_prints_its_whole_traceback(semdice_zip, program, patch):
    """Through the real entry point, as a user sees it: the traceback down to the failing call, and status 1."""
    argv = (
        ["--pretrained", str(semdice_zip), "--env", "Pendulum-v1"]
        if program.startswith("sb3_semdice.finetune")
        else ["train", *SEMDICE_TINY]
    )
    script = f"import {program} as cli; cli.{patch} = lambda: None; cli.main({argv!r})"
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=120
    )
    assert result.returncode == 1
    assert result.stderr.startswith("Traceback (most recent call last):")
    assert f"{patch}(" in result.stderr  # the failing call's line
    assert result.stderr.strip().splitlines()[-1].startswith("TypeError: <lambda>() takes 0 positional arguments")


def _raise_type_error() -> None:
    raise TypeError("raised outside sb3-semdice")


def test_only_the_checks_raise_mistakes():
    def error_of(function, *args) -> BaseException:
        try:
            function(*args)
        except Exception as error:
            return error
        raise AssertionError("no error")

    # Our checks: raise statements of sb3-semdice.
    assert raised_by_a_check(error_of(check_n_timesteps, 0, "here"))
    assert raised_by_a_check(error_of(parse_settings, ["x"], "-params"))
    # A failed call inside sb3-semdice, a raise outside it, an error of another kind, an error without a message.
    assert not raised_by_a_check(error_of(check_n_timesteps))
    assert not raised_by_a_check(error_of(_raise_type_error))
    assert not raised_by_a_check(KeyError("gamma"))
    assert not raised_by_a_check(ValueError(""))
    # A script named as checking its arguments.
    assert raised_by_a_check(error_of(_raise_type_error), [Path(__file__).resolve()])


def test_one_line_mistakes_ends_in_one_line_and_lets_bugs_through():
    with pytest.raises(SystemExit, match=r"^prog: error: n_timesteps must be a whole number .* got 0 in the\s"):
        with one_line_mistakes("prog: "):
            check_n_timesteps(0, "the\nfile")
    with pytest.raises(TypeError, match="raised outside sb3-semdice"):
        with one_line_mistakes("prog: "):
            _raise_type_error()
    assert module_file("rl_zoo3.record_video").name == "record_video.py"


def test_tuning_closes_its_database_connections(tmp_path, monkeypatch):
    disposed = []
    dispose = sqlalchemy.engine.Engine.dispose

    def recording_dispose(engine, *args, **kwargs):
        disposed.append(str(engine.url))
        return dispose(engine, *args, **kwargs)

    monkeypatch.setattr(sqlalchemy.engine.Engine, "dispose", recording_dispose)
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'study.db'}"
    zoo_main([
        "train", *SEMDICE_TINY, "buffer_size:1024", "-n", "30", "-optimize", "--n-trials", "1",
        "--n-evaluations", "1", "--eval-episodes", "1", "--sampler", "random", "--no-optim-plots",
        "--storage", url, "--study-name", "study",
    ])  # fmt: skip
    assert disposed == [url]
    storage = optuna.storages.RDBStorage(url)
    try:
        assert len(optuna.load_study(study_name="study", storage=storage).trials) == 1
    finally:
        storage.engine.dispose()
