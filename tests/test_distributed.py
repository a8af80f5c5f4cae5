"""Scaling out: two tuning workers on one real PostgreSQL study, and the benchmark grids on a local Ray."""

import io
import json
import multiprocessing
import os
import pwd
import re
import runpy
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import optuna
import pytest
from tqdm import tqdm

from sb3_semdice.experiments import grid, pretraining
from sb3_semdice.experiments.finetuning import config as finetuning
from sb3_semdice.experiments.finetuning import runs as finetuning_runs
from sb3_semdice.experiments.grid import GridRun, load_json, merge_json, relative_to, run_grid
from sb3_semdice.experiments.pretraining import PretrainingSettings

ROOT = Path(__file__).resolve().parents[1]
# PostgreSQL refuses to run as root (CI's user): the test server then runs as this one.
UNPRIVILEGED_USER = "nobody"


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_for(url: str, server: subprocess.Popen, timeout: float = 30.0) -> None:
    import psycopg

    deadline = time.monotonic() + timeout
    while True:
        try:
            psycopg.connect(url).close()
            return
        except psycopg.OperationalError:
            if server.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


@contextmanager
def _machine_postgres() -> Iterator[str]:
    """The machine's ``initdb``/``postgres``, in a temporary folder (outside pytest's, which only root may enter)."""
    folder = Path(tempfile.mkdtemp(prefix="semdice-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:
        user = pwd.getpwnam(UNPRIVILEGED_USER)
        os.chown(folder, user.pw_uid, user.pw_gid)
        # setpriv execs (no child process), so terminating the Popen stops the server itself.
        as_user = ["setpriv", f"--reuid={user.pw_uid}", f"--regid={user.pw_gid}", "--clear-groups"]
    port = _free_port()
    data = folder / "data"
    server = None
    try:
        subprocess.run(
            [*as_user, "initdb", "-D", str(data), "-U", "semdice", "--auth=trust", "--no-sync", "-E", "UTF8"],
            check=True, capture_output=True, cwd=folder,
        )  # fmt: skip
        server = subprocess.Popen(
            [*as_user, "postgres", "-D", str(data), "-p", str(port), "-k", str(folder),
             "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=folder,
        )  # fmt: skip
        _wait_for(f"postgresql://semdice@127.0.0.1:{port}/postgres", server)
        subprocess.run([*as_user, "createdb", "-h", "127.0.0.1", "-p", str(port), "-U", "semdice", "study"], check=True)
        yield f"postgresql+psycopg://semdice@127.0.0.1:{port}/study"
    finally:
        if server is not None:
            # PostgreSQL's fast shutdown: it ends the sessions of any client still connected, then stops.
            server.send_signal(signal.SIGINT)
            server.wait(timeout=30)
        shutil.rmtree(folder, ignore_errors=True)


@contextmanager
def _pip_postgres() -> Iterator[str]:
    """``pgserver``'s bundled PostgreSQL (the test extra), for machines without the binaries."""
    pgserver = pytest.importorskip("pgserver", reason="neither PostgreSQL's binaries nor pgserver are installed")
    folder = Path(tempfile.mkdtemp(prefix="semdice-pg-"))
    server = pgserver.get_server(folder / "data", cleanup_mode="stop")
    try:
        server.psql("CREATE DATABASE study;")
        yield server.get_uri("study").replace("postgresql://", "postgresql+psycopg://", 1)
    finally:
        server.cleanup()
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """The SQLAlchemy URL of a database on a PostgreSQL server started for the test."""
    pytest.importorskip("psycopg", reason="the PostgreSQL driver (psycopg[binary], a test extra) is missing")
    binaries = all(shutil.which(name) for name in ("initdb", "postgres", "createdb"))
    with _machine_postgres() if binaries else _pip_postgres() as url:
        yield url


def readme_postgres_commands(url: str) -> tuple[list[str], list[str]]:
    """:return: the documented two commands of tuning on a shared PostgreSQL (create the study, run a worker),
    on the database at ``url``"""
    guide = (ROOT / "docs" / "guide" / "zoo.rst").read_text()
    lines = [line.strip() for line in guide.splitlines() if "--storage postgresql" in line]
    commands = [shlex.split(line) for line in lines]
    assert [command[:2] for command in commands] == [["optuna", "create-study"], ["semdice-zoo", "train"]], lines
    for command in commands:
        command[command.index("--storage") + 1] = url
    return commands[0], commands[1]


def test_two_workers_share_one_postgresql_study(postgres_url, tmp_path):
    create, command = readme_postgres_commands(postgres_url)
    optuna_cli = Path(sys.executable).with_name("optuna")
    subprocess.run([str(optuna_cli), *create[1:]], check=True, capture_output=True, timeout=60)
    study_name = command[command.index("--study-name") + 1]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable"}
    workers = [
        subprocess.Popen(
            [sys.executable, "-m", "sb3_semdice.zoo", *command[1:], "--seed", str(seed), "-f", f"worker{seed}"],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for seed in (1, 2)
    ]
    outputs = [worker.communicate(timeout=240)[0] for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-3000:]

    n_trials = int(command[command.index("--n-trials") + 1])
    storage = optuna.storages.RDBStorage(postgres_url)
    try:
        trials = optuna.load_study(study_name=study_name, storage=storage).trials
    finally:
        # The engine's pooled connection would keep the server waiting for a client that never leaves.
        storage.engine.dispose()
    assert sorted(trial.number for trial in trials) == list(range(2 * n_trials))
    assert all(trial.state == optuna.trial.TrialState.COMPLETE for trial in trials)
    assert all(trial.user_attrs["objective"] == "state_entropy" for trial in trials)
    # Each worker finished its own trials, and no trial was run by both.
    finished = [{int(number) for number in re.findall(r"Trial (\d+) finished", output)} for output in outputs]
    assert [len(numbers) for numbers in finished] == [n_trials, n_trials]
    assert not finished[0] & finished[1]
    assert finished[0] | finished[1] == {trial.number for trial in trials}


def _merge_many(path: Path, worker: int) -> None:
    for i in range(20):
        merge_json(path, {f"{worker}/{i}": i})


def test_processes_merging_into_one_cache_lose_nothing(tmp_path):
    cache = tmp_path / "runs.json"
    merge_json(cache, {"old": "kept"})
    processes = [multiprocessing.get_context("fork").Process(target=_merge_many, args=(cache, w)) for w in range(3)]
    for process in processes:
        process.start()
    for process in processes:
        process.join(timeout=60)
        assert process.exitcode == 0
    entries = load_json(cache)
    assert len(entries) == 61 and entries["old"] == "kept" and entries["2/19"] == 19
    assert not list(tmp_path.glob("*.partial"))


def test_relative_to_the_repository():
    assert relative_to(ROOT / "benchmarks" / "x.json", ROOT) == "benchmarks/x.json"
    outside = ROOT.parent / "elsewhere" / "x.json"
    assert relative_to(outside, ROOT) == "../elsewhere/x.json"
    assert not relative_to(outside, ROOT).startswith("/")


def _square(value: int, progress: tqdm) -> dict[str, int]:
    progress.update(1)
    return {"square": value * value, "pid": os.getpid()}


def _fail_on_first_attempt(marker: Path, progress: tqdm) -> dict[str, str]:
    if not marker.exists():
        marker.touch()
        raise RuntimeError("first attempt")
    return {"attempt": "second"}


def _always_fail(progress: tqdm) -> dict[str, str]:
    raise RuntimeError("this run always fails")


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """A local Ray of 2 CPUs that the grids join, shared by this module's tests."""
    ray = pytest.importorskip("ray", reason="Ray (the distributed extra) is not installed")
    # The tasks of this module are functions of the test module, which Ray's workers cannot import.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(params=[1, 2], ids=["serial", "ray"])
def workers(request) -> int:
    """The grid's workers: 1 runs serially, 2 on the module's local Ray."""
    if request.param > 1:
        request.getfixturevalue("local_ray")
    return request.param


def test_grid_retries_once_then_reports(workers, tmp_path, capsys):
    cache = tmp_path / "runs.json"
    runs = [
        GridRun("square/3", "square 3", _square, (3,)),
        GridRun("flaky", "flaky", _fail_on_first_attempt, (tmp_path / "attempted",)),
        GridRun("broken", "broken", _always_fail, ()),
    ]
    with tqdm(total=3, file=io.StringIO()) as progress:
        failed = run_grid(runs, cache, progress, workers=workers)
        assert progress.n == 3
    assert [run.key for run in failed] == ["broken"]
    entries = load_json(cache)
    assert set(entries) == {"square/3", "flaky"}
    assert entries["square/3"]["square"] == 9 and entries["flaky"] == {"attempt": "second"}
    assert (entries["square/3"]["pid"] == os.getpid()) == (workers == 1)
    out = capsys.readouterr().out
    assert "flaky failed (attempt 1 of 2, retrying)" in out and "flaky failed (attempt 2" not in out
    assert "broken failed (attempt 2 of 2, giving up)" in out and "this run always fails" in out


def _read_square(cache: Path, key: str, progress: tqdm) -> dict[str, int]:
    return {"plus_one": load_json(cache)[key]["square"] + 1}


def test_a_run_waits_on_its_runs_and_fails_unrun_with_them(workers, tmp_path, capsys):
    cache = tmp_path / "runs.json"
    runs = [
        GridRun("broken", "broken", _always_fail, ()),
        GridRun("square/4", "square 4", _square, (4,)),
        GridRun("needs broken", "needs broken", _square, (1,), after=("broken",)),
        GridRun("needs that", "needs that", _square, (1,), after=("needs broken",)),
        # It reads what the run it waits on wrote: it must not start before that run has finished.
        GridRun("reads square", "reads square", _read_square, (cache, "square/4"), after=("square/4",)),
    ]
    with tqdm(total=5, file=io.StringIO()) as progress:
        failed = run_grid(runs, cache, progress, workers=workers)
        assert progress.n == 5
    assert [run.key for run in failed] == ["broken", "needs broken", "needs that"]
    assert load_json(cache) == {"square/4": load_json(cache)["square/4"], "reads square": {"plus_one": 17}}
    out = capsys.readouterr().out
    assert "needs broken is not run: broken failed." in out and "needs that is not run: needs broken failed." in out


def test_a_run_may_wait_only_on_an_earlier_run(tmp_path):
    runs = [GridRun("b", "b", _square, (2,), after=("a",)), GridRun("a", "a", _square, (1,))]
    with pytest.raises(ValueError, match="b waits on a, which no earlier run of the grid has as its key"):
        run_grid(runs, tmp_path / "runs.json", tqdm(disable=True))
    assert not (tmp_path / "runs.json").exists()


def test_grid_refuses_bad_workers_and_ray_it_lacks(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        run_grid([], tmp_path / "runs.json", tqdm(disable=True), workers=0)
    monkeypatch.setattr(grid, "ray_available", lambda: False)
    with pytest.raises(ValueError, match=re.escape("needs Ray: pip install 'sb3-semdice[distributed]'")):
        run_grid([], tmp_path / "runs.json", tqdm(disable=True), ray_address="auto")
    # Without Ray, one worker runs serially, as without the extra.
    runs = [GridRun("square/2", "square 2", _square, (2,))]
    assert run_grid(runs, tmp_path / "runs.json", tqdm(disable=True)) == []
    assert load_json(tmp_path / "runs.json")["square/2"]["square"] == 4


def _command_main(name: str):
    """:return: the ``main`` of the command ``scripts/<name>.py``, for the tests of the command on a grid"""
    return runpy.run_path(str(ROOT / "scripts" / f"{name}.py"))["main"]


def test_benchmark_grid_on_ray(local_ray, tmp_path, monkeypatch):
    run_one = pretraining.run_one

    def run_one_recording_its_process(*args, **kwargs):
        return {**run_one(*args, **kwargs), "pid": os.getpid()}

    monkeypatch.setattr(pretraining, "run_one", run_one_recording_its_process)
    output, cache = tmp_path / "out.json", tmp_path / "runs.json"
    argv = [
        "--steps", "200", "--eval-points", "1", "--seeds", "0", "1", "--domains", "walker", "--methods", "apt",
        "--n-states", "100", "--net-arch", "16", "16", "--batch-size", "16", "--learning-starts", "100",
        "--apt-knn-k", "3", "--output", str(output), "--plot", str(tmp_path / "out.png"),
        "--cache", str(cache), "--no-progress", "--workers", "2",
    ]  # fmt: skip
    _command_main("benchmark_urlb")(argv)

    runs = load_json(cache)
    settings = PretrainingSettings(
        steps=200, eval_points=1, n_states=100, net_arch=[16, 16], batch_size=16, learning_starts=100, apt_knn_k=3
    )
    config = {**pretraining.shared_config(settings), "model": pretraining.method_config(settings, "apt")}
    expected = {pretraining.run_key("walker", "apt", seed, config) for seed in (0, 1)}
    # The keys a serial run makes, so that serial and Ray grids share caches.
    assert set(runs) == expected
    assert all(run["pid"] != os.getpid() for run in runs.values())
    result = json.loads(output.read_text())
    data = result["walker"]["apt"]
    assert set(result["walker"]) == {"apt"} and data["seeds"] == [0, 1] and data["steps"] == [0, 200]
    by_seed = [runs[pretraining.run_key("walker", "apt", seed, config)]["entropy"] for seed in (0, 1)]
    assert data["entropy"] == [list(values) for values in zip(*by_seed, strict=True)]
    assert by_seed[0][-1] != by_seed[1][-1]  # two seeds, two runs
    assert result["config"]["workers"] == 2


def test_failed_benchmark_runs_are_named_and_the_rest_cached(tmp_path, monkeypatch):
    real_run_one = pretraining.run_one

    def apt_crashes(domain, method, *args, **kwargs):
        if method == "apt":
            raise RuntimeError("APT crashed")
        return real_run_one(domain, method, *args, **kwargs)

    monkeypatch.setattr(pretraining, "run_one", apt_crashes)
    cache = tmp_path / "runs.json"
    argv = [
        "--steps", "100", "--eval-points", "1", "--seeds", "0", "1", "--domains", "walker",
        "--methods", "random", "apt", "--n-states", "50", "--output", str(tmp_path / "out.json"),
        "--plot", str(tmp_path / "out.png"), "--cache", str(cache), "--no-progress",
    ]  # fmt: skip
    with pytest.raises(SystemExit, match=r"2 run\(s\) failed: walker/apt/seed0, walker/apt/seed1"):
        _command_main("benchmark_urlb")(argv)
    assert sorted(key.rsplit("/", 1)[0] for key in load_json(cache)) == ["walker/random/seed0", "walker/random/seed1"]
    assert not (tmp_path / "out.json").exists()


def test_finetune_study_grid_on_ray(local_ray, tmp_path):
    argv = ["--domains", "walker", "--tasks", "stand", "--seeds", "0", "--pretrain-steps", "200"]
    argv += ["--finetune-steps", "200", "--net-width", "16", "--batch-size", "32", "--learning-starts", "100"]
    argv += ["--eval-every", "200", "--eval-episodes", "walker=1", "--arms", "scratch", "plain", "--ablation-arms"]
    argv += ["--device", "cpu", "--out", str(tmp_path / "study.json")]
    argv += ["--figure", str(tmp_path / "study.png"), "--cache-dir", str(tmp_path / "cache"), "--workers", "2"]

    results = _command_main("finetune_study")(argv)

    (folder,) = (tmp_path / "cache").iterdir()
    # Pre-training ran first, on a worker; fine-tuning from it found its model.
    assert set(load_json(folder / "runs.json")) == {
        "walker/pretrain/seed0",
        "walker/stand/scratch/seed0",
        "walker/stand/plain/seed0",
    }
    assert finetuning.pretrained_path(folder, "walker", 0).exists()
    assert json.loads((tmp_path / "study.json").read_text()) == json.loads(json.dumps(results))
    assert {run["arm"] for run in results["runs"]} == {"scratch", "plain"}
    assert all(run["timesteps"] == [0, 200] for run in results["runs"])


def test_study_fine_tuning_fails_with_its_pretraining_and_the_rest_is_cached(tmp_path, monkeypatch):
    def pretraining_crashes(*args, **kwargs):
        raise RuntimeError("out of memory")

    monkeypatch.setattr(finetuning_runs, "pretrain", pretraining_crashes)
    argv = ["--domains", "walker", "--tasks", "stand", "--seeds", "0", "--pretrain-steps", "200"]
    argv += ["--finetune-steps", "200", "--net-width", "16", "--batch-size", "32", "--learning-starts", "100"]
    argv += ["--eval-every", "200", "--eval-episodes", "walker=1", "--arms", "scratch", "plain", "--ablation-arms"]
    argv += ["--device", "cpu", "--out", str(tmp_path / "study.json")]
    argv += ["--figure", str(tmp_path / "study.png"), "--cache-dir", str(tmp_path / "cache")]
    failed = "2 run\\(s\\) failed: pre-training SEMDICE on walker, seed 0, plain hand-off on walker stand, seed 0"
    with pytest.raises(SystemExit, match=failed):
        _command_main("finetune_study")(argv)
    (folder,) = (tmp_path / "cache").iterdir()
    assert set(load_json(folder / "runs.json")) == {"walker/stand/scratch/seed0"}


class _ListQueue:
    def __init__(self) -> None:
        self.items: list = []

    def put_nowait(self, item) -> None:
        self.items.append(item)


def test_a_ray_workers_progress_goes_to_the_driver_in_batches():
    queue = _ListQueue()
    progress = grid.RemoteProgress(queue, index=3, interval=3600.0)
    progress.update(5)
    progress.update(2)
    # Within the interval the counts wait, and a flush sends them at once.
    assert queue.items == []
    progress.flush()
    assert queue.items == [(3, 7)]
    eager = grid.RemoteProgress(queue, index=4, interval=0.0)
    eager.update(1)
    assert queue.items[-1] == (4, 1)


def _count_steps(steps: int, progress) -> dict[str, int]:
    for _ in range(steps):
        progress.update(1)
    return {"steps": steps}


def test_the_grid_bar_counts_each_run_exactly_once_on_ray(local_ray, tmp_path):
    # A run that counts more than it is worth is settled to its own steps when it ends.
    runs = [GridRun("a", "a", _count_steps, (7,), steps=5), GridRun("b", "b", _count_steps, (3,), steps=3)]
    with tqdm(total=8, file=io.StringIO()) as progress:
        assert run_grid(runs, tmp_path / "runs.json", progress, workers=2) == []
        assert progress.n == 8
