"""
Grids of independent runs (the benchmark and study scripts' (domain, task, method, seed) runs), serially
or as Ray tasks, with every finished run merged at once into a JSON cache that several processes may share.

* **Serial** (the default, and without Ray installed): the runs go one after another in this process.
* **Ray** (``pip install "sb3-semdice[distributed]"``): each run is a Ray task of one CPU, on a local
  Ray of ``workers`` CPUs started for the grid, on the cluster at ``ray_address``, or on the Ray that
  the caller already initialised. Workers return their results; only this process writes the cache.

Either way a run starts as soon as the runs it waits on (:class:`GridRun`'s ``after``) have finished, and a run that
raises is retried once (unless it raises :class:`PermanentRunError`) and, if it fails again, reported while the rest
of the grid goes on, less the runs that wait on it; an interrupted grid loses only its unfinished runs, and a
cache found corrupt when a run is merged in loses nothing (:func:`merge_json`). One progress bar counts the grid's
steps.
"""

from __future__ import annotations

import importlib.util
import json
import os
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock
from tqdm import tqdm

from sb3_semdice.common.files import atomic_write_text

# A failed run goes once more before it is reported: a crash on one node should not cost a grid its run.
ATTEMPTS = 2


class PermanentRunError(RuntimeError):
    """A run's error that another attempt would only repeat (it follows from the run's inputs): reported at once."""


@dataclass(frozen=True)
class GridRun:
    """
    One run of a grid.

    :param key: its key in the cache
    :param name: what the progress bar and the failure report call it
    :param function: called as ``function(*args, progress)``, returns the run's (JSON-able) result. On Ray it
        must be picklable (a module-level function) and ``progress`` a :class:`RemoteProgress` (``update``, ``write``
        and ``set_postfix_str`` of tqdm's), whose counts advance the driver's bar while the run goes on.
    :param args: the positional arguments of ``function``; the progress bar comes after them
    :param steps: the progress it counts for (e.g. its env steps)
    :param after: the keys of earlier runs of the grid whose results it needs (e.g. the pre-training of the model
        it fine-tunes): it starts once they have finished, and fails, unrun, with any of them
    """

    key: str
    name: str
    function: Callable[..., Any]
    args: tuple[Any, ...]
    steps: int = 1
    after: tuple[str, ...] = ()


class CorruptJSONError(ValueError):
    """A JSON file of the experiments that does not hold a JSON object: cut short, or edited into something else."""


def load_json(path: Path) -> dict[str, Any]:
    """
    :return: the JSON object in ``path``, or ``{}`` where there is no such file
    :raises CorruptJSONError: where the file holds no JSON object; the message names it
    """
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CorruptJSONError(
            f"{path} is not valid JSON ({error}): it was cut short or edited. Mend it, or move it aside to start "
            "afresh (its finished runs are then run again)."
        ) from error
    if not isinstance(data, dict):
        raise CorruptJSONError(f"{path} holds a JSON {type(data).__name__}, not an object: mend it or move it aside.")
    return data


def _json_value(value: Any) -> Any:
    """
    ``json.dumps``'s fallback: a NumPy scalar or array (a run's ``np.float32`` mean, say) as the Python number or list
    it holds.

    :raises TypeError: For anything else JSON cannot hold, naming its type.
    """
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(
        f"A {type(value).__name__} cannot be written to JSON: return numbers, strings, lists and dicts of them."
    )


def save_json(path: Path, data: Any) -> None:
    """
    Write ``data`` through :func:`~sb3_semdice.common.files.atomic_write_text`: never half a file. NumPy scalars and
    arrays are written as the numbers they hold.
    """
    atomic_write_text(path, json.dumps(data, indent=1, default=_json_value) + "\n")


def merge_json(path: Path, entries: dict[str, Any]) -> dict[str, Any]:
    """
    Add ``entries`` to the JSON object in ``path`` (other processes may write it too: this holds its lock
    while it reads and writes, so none of their entries is lost).

    A corrupt file (:class:`CorruptJSONError`) does not cost ``entries``, which are often a run that just finished:
    it is moved aside to ``<name>.corrupt-<time>``, ``entries`` are written in its place, and a warning names both.

    :return: the merged object, as written
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(path.with_name(f"{path.name}.lock")):
        try:
            merged = {**load_json(path), **entries}
        except CorruptJSONError as error:
            aside = path.with_name(f"{path.name}.corrupt-{datetime.now():%Y%m%dT%H%M%S%f}")
            os.replace(path, aside)
            warnings.warn(
                f"{error} Moved it to {aside} and wrote the new entries to a fresh {path}; the entries of {aside} "
                f"are not in it (mend {aside} and merge it back to keep them).",
                stacklevel=2,
            )
            merged = dict(entries)
        save_json(path, merged)
    return merged


def relative_to(path: Path | str, root: Path) -> str:
    """
    A path as a JSON records it: relative to ``root``, so that the file does not record the machine's folders,
    also when it lies outside ``root`` (then it starts with ``..``).

    :return: ``path`` relative to ``root``; absolute only where no relative path exists (another drive)
    """
    resolved = Path(path).resolve()
    try:
        return Path(os.path.relpath(resolved, root.resolve())).as_posix()
    except ValueError:
        return str(resolved)


def ray_available() -> bool:
    """:return: whether Ray is installed (the ``distributed`` extra)"""
    return importlib.util.find_spec("ray") is not None


class RemoteProgress:
    """
    A Ray worker's stand-in for the grid's progress bar: what a run counts (its env steps) goes to the driver through
    a queue, a batch at most every ``interval`` seconds, so that the grid's bar advances while the run goes on.

    :param queue: where the counts go, as ``(index, steps)``: a ``ray.util.queue.Queue`` (or anything with
        ``put_nowait``)
    :param index: the run's index in the grid
    :param interval: the least seconds between two batches
    """

    def __init__(self, queue: Any, index: int, interval: float = 1.0) -> None:
        self.queue = queue
        self.index = index
        self.interval = interval
        self._pending = 0
        self._sent = time.monotonic()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more steps of the run."""
        self._pending += n
        if time.monotonic() - self._sent >= self.interval:
            self.flush()

    def flush(self) -> None:
        """Send what is counted and not yet sent."""
        if self._pending:
            self.queue.put_nowait((self.index, self._pending))
            self._pending = 0
        self._sent = time.monotonic()

    def write(self, text: str) -> None:
        """Print a line (Ray forwards a worker's output to the driver)."""
        print(text, flush=True)

    def set_postfix_str(self, text: str) -> None:
        """The driver's bar names the runs; a worker's name changes nothing."""


def _call(function: Callable[..., Any], args: tuple[Any, ...], queue: Any, index: int) -> Any:
    """Run one grid run in a Ray worker, counting its steps into the driver's progress bar as it goes."""
    progress = RemoteProgress(queue, index)
    try:
        return function(*args, progress)
    finally:
        progress.flush()


@contextmanager
def _ray_session(workers: int, ray_address: str | None) -> Iterator[Any]:
    """Join the cluster at ``ray_address``, or start a local Ray of ``workers`` CPUs; reuse a Ray already up."""
    import ray

    started = not ray.is_initialized()
    if started:
        if ray_address is not None:
            ray.init(address=ray_address)
        else:
            ray.init(num_cpus=workers, include_dashboard=False)
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def check_backend(workers: int, ray_address: str | None) -> bool:
    """
    :param workers: CPUs of the local Ray (1: run serially, unless ``ray_address`` is given)
    :param ray_address: address of a Ray cluster to join, or ``None``
    :return: whether the grid runs on Ray
    """
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}.")
    distributed = workers > 1 or ray_address is not None
    if distributed and not ray_available():
        raise ValueError(
            "more than one worker, or a ray_address, needs Ray: pip install 'sb3-semdice[distributed]' "
            "(or use one worker)."
        )
    return distributed


def run_grid(
    runs: Sequence[GridRun],
    cache: Path,
    progress: tqdm,
    workers: int = 1,
    ray_address: str | None = None,
) -> list[GridRun]:
    """
    Do every run, merging each result into ``cache`` under its key as soon as it finishes.

    :param runs: the runs to do (those the cache lacks), each after the runs it waits on; the others may run at the
        same time, started in this order
    :param cache: the JSON cache of finished runs, shared with other processes
    :param progress: the grid's progress bar; each finished run advances it to account for exactly its ``steps``
    :param workers: CPUs of a local Ray started for the grid; 1 runs serially
    :param ray_address: a Ray cluster to run on instead (e.g. ``"auto"`` or ``"ray://HEAD:10001"``)
    :return: the runs that failed every attempt (each failure's traceback is written above the bar), and those that
        waited on one of them
    :raises ValueError: for a run that waits on a key no earlier run has
    """
    _check_order(runs)
    if check_backend(workers, ray_address):
        with _ray_session(workers, ray_address) as ray:
            return _run_on_ray(ray, runs, cache, progress)
    return _run_serially(runs, cache, progress)


def _check_order(runs: Sequence[GridRun]) -> None:
    earlier: set[str] = set()
    for run in runs:
        if unknown := sorted(set(run.after) - earlier):
            raise ValueError(
                f"{run.name} waits on {', '.join(unknown)}, which no earlier run of the grid has as its key: put "
                "the runs it needs before it."
            )
        earlier.add(run.key)


def _skip(progress: tqdm, run: GridRun, failed: set[str]) -> None:
    needed = ", ".join(key for key in run.after if key in failed)
    progress.write(f"{run.name} is not run: {needed} failed.")


def _gives_up(error: BaseException, attempt: int) -> bool:
    """:return: whether a run that raised ``error`` at ``attempt`` is not tried again"""
    return attempt >= ATTEMPTS or isinstance(error, PermanentRunError)


def _report(progress: tqdm, run: GridRun, attempt: int, gives_up: bool, error: str) -> None:
    again = "giving up" if gives_up else "retrying"
    progress.write(f"{run.name} failed (attempt {attempt} of {ATTEMPTS}, {again}):\n{error}")


def _run_serially(runs: Sequence[GridRun], cache: Path, progress: tqdm) -> list[GridRun]:
    failed: list[GridRun] = []
    for run in runs:
        start = progress.n
        failed_keys = {failure.key for failure in failed}
        if failed_keys.intersection(run.after):
            _skip(progress, run, failed_keys)
            failed.append(run)
            progress.update(run.steps)
            continue
        for attempt in range(1, ATTEMPTS + 1):
            progress.set_postfix_str(run.name)
            try:
                result = run.function(*run.args, progress)
            except Exception as error:  # any error of one run; the grid goes on
                gives_up = _gives_up(error, attempt)
                _report(progress, run, attempt, gives_up, traceback.format_exc())
                # A failed attempt's partial progress does not count.
                progress.n = start
                progress.refresh()
                if gives_up:
                    failed.append(run)
                    break
            else:
                merge_json(cache, {run.key: result})
                break
        progress.n = start + run.steps
        progress.refresh()
    return failed


def _run_on_ray(ray: Any, runs: Sequence[GridRun], cache: Path, progress: tqdm) -> list[GridRun]:
    from ray.util.queue import Queue

    # Retried here, not by Ray, so that both backends retry the same way.
    task = ray.remote(num_cpus=1, max_retries=0)(_call)
    counts = Queue()
    # The steps each run in flight has counted so far, which its end replaces by exactly its own steps.
    counted = dict.fromkeys(range(len(runs)), 0)

    def drain() -> None:
        for index, steps in counts.get_nowait_batch(counts.qsize()):
            counted[index] += steps
            progress.update(steps)

    def settle(index: int, steps: int) -> None:
        drain()
        progress.update(steps - counted[index])
        counted[index] = 0

    attempts = dict.fromkeys(range(len(runs)), 0)
    in_flight: dict[Any, int] = {}
    waiting = list(range(len(runs)))
    finished: set[str] = set()
    failed: list[GridRun] = []

    def submit(index: int) -> None:
        attempts[index] += 1
        in_flight[task.remote(runs[index].function, runs[index].args, counts, index)] = index

    def submit_ready() -> None:
        failed_keys = {run.key for run in failed}
        for index in list(waiting):
            run = runs[index]
            if failed_keys.intersection(run.after):
                waiting.remove(index)
                _skip(progress, run, failed_keys)
                failed.append(run)
                progress.update(run.steps)
                failed_keys.add(run.key)
            elif finished.issuperset(run.after):
                waiting.remove(index)
                submit(index)

    submit_ready()
    while in_flight:
        ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
        drain()
        if not ready:
            continue
        (done,) = ready
        index = in_flight.pop(done)
        run = runs[index]
        try:
            result = ray.get(done)
        except Exception as error:  # the run raised (a RayTaskError, also an instance of its cause) or its worker died
            gives_up = _gives_up(error, attempts[index])
            _report(progress, run, attempts[index], gives_up, str(error))
            if not gives_up:
                # A failed attempt's partial progress does not count.
                settle(index, 0)
                submit(index)
                continue
            failed.append(run)
        else:
            merge_json(cache, {run.key: result})
            finished.add(run.key)
            progress.set_postfix_str(run.name)
        settle(index, run.steps)
        submit_ready()
    return failed


def failure_message(failed: Sequence[GridRun]) -> str:
    """:return: the error a script exits with when runs of its grid failed"""
    names = ", ".join(run.name for run in failed)
    return f"error: {len(failed)} run(s) failed: {names}. The others are cached; run again to retry these."


class GridFailure(RuntimeError):
    """
    Runs of a grid failed every attempt: what a function that runs a grid for its caller raises.

    :param failed: the runs that failed; the message names them (:func:`failure_message`)
    """

    def __init__(self, failed: Sequence[GridRun]) -> None:
        super().__init__(failure_message(failed))
        self.failed = list(failed)
