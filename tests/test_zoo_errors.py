"""The zoo's user errors end in one line that names the cause and the fix, and a run without any update says so."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ENV = "Pendulum-v1"
ZOO = [sys.executable, "-m", "sb3_semdice.zoo"]
WALKER = "urlb/walker-pretrain-v0"


def _zoo(*args: str, cwd: Path, **env_vars: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable", **env_vars}
    return subprocess.run([*ZOO, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=180)


def _assert_one_line_error(result: subprocess.CompletedProcess, message: str) -> None:
    assert result.returncode != 0
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("semdice-zoo ") and message in last_line, result.stderr[-3000:]


@pytest.fixture(scope="module")
def untrained_walker(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """``semdice-zoo train`` for fewer steps than learning_starts: the folder, and what the command printed."""
    folder = tmp_path_factory.mktemp("zoo")
    result = _zoo(
        "train", "--algo", "semdice", "--env", WALKER, "-n", "50", "-f", "logs",
        "--eval-freq", "-1", "--num-threads", "1",
        "--hyperparams", "learning_starts:100", "batch_size:32", "buffer_size:1000",
        "policy_kwargs:dict(net_arch=[8],state_net_arch=[8])", cwd=folder,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    return folder, result


def test_zoo_train_without_any_update_warns(untrained_walker):
    _, result = untrained_walker
    assert "total_timesteps=50 ends at env step 50, before any update" in result.stderr
    assert "learning_starts=100" in result.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["train", "--algo", "semdice", "--env", ENV, "-n", "10", "--hyperparams", "gamma:1.5"],
            "gamma must be in (0, 1], got 1.5",
        ),
        (["train", "--algo", "semdice", "--env", "NoSuchEnv-v0", "-n", "10"], "NoSuchEnv-v0 not found"),
        (
            ["train", "--algo", "sac", "--env", ENV, "-n", "10", "--pretrained", "missing.zip"],
            "--pretrained missing.zip: No SEMDICE model at 'missing.zip'",
        ),
        (
            ["train", "--algo", "sac", "--env", ENV, "-n", "10", "--pretrained", "missing.zip", "--trial-steps", "0"],
            "WarmStart trial_steps must be an int >= 1, not 0.",
        ),
        (
            [
                "train",
                "--algo",
                "sac",
                "--env",
                ENV,
                "--pretrained",
                "missing.zip",
                "--expansion",
                "--trial-starts",
                "2",
            ],
            "--expansion replaces the warm start: drop --trial-starts, or --expansion.",
        ),
        (
            ["train", "--algo", "td3", "--env", ENV, "-n", "10", "--pretrained", "missing.zip", "--expansion"],
            "--expansion is built on SAC, not --algo td3: pass --algo sac.",
        ),
        (["train", "--algo", "sac", "--env", ENV, "-n", "10", "--expansion"], "--expansion needs --pretrained PATH."),
        (
            ["enjoy", "--algo", "semdice", "--env", ENV, "-f", "no_logs", "--no-render"],
            "no_logs/semdice folder was not found",
        ),
    ],
)
def test_zoo_user_errors_are_one_line(tmp_path, args, message):
    _assert_one_line_error(_zoo(*args, cwd=tmp_path), message)


def test_zoo_record_video_without_opengl_advises_mujoco_gl_egl(untrained_walker):
    folder, _ = untrained_walker
    result = _zoo(
        "record_video", "--algo", "semdice", "--env", WALKER, "-f", "logs", "-n", "5", "-o", "videos", cwd=folder
    )
    _assert_one_line_error(result, "MUJOCO_GL=disable gives none")
    assert "Set MUJOCO_GL=egl" in result.stderr


def test_zoo_enjoy_without_a_display_advises_no_render(untrained_walker):
    folder, _ = untrained_walker
    env = {name: value for name, value in os.environ.items() if name not in ("DISPLAY", "WAYLAND_DISPLAY")}
    command = [*ZOO, "enjoy", "--algo", "semdice", "--env", WALKER, "-f", "logs", "-n", "5"]
    result = subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True, timeout=180)
    _assert_one_line_error(result, "pass --no-render")
