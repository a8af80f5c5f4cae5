"""The grid's JSON files: written whole, a corrupt one named in its error, a finished run kept whatever the cache."""

import json
import re
from pathlib import Path

import pytest
from tqdm import tqdm

from sb3_semdice.experiments.grid import (
    CorruptJSONError,
    GridRun,
    PermanentRunError,
    load_json,
    merge_json,
    run_grid,
    save_json,
)


def _square(value: int, progress: tqdm) -> dict[str, int]:
    progress.update(1)
    return {"square": value * value}


def _refuse(progress: tqdm) -> None:
    raise PermanentRunError("a retry would only repeat this")


def _truncated_cache(folder: Path) -> tuple[Path, str]:
    cache = folder / "runs.json"
    save_json(cache, {"old/run": {"square": 1}})
    text = cache.read_text()[:-5]
    cache.write_text(text)
    return cache, text


def test_save_json_writes_the_same_bytes_through_a_temporary_file(tmp_path):
    path = tmp_path / "folder" / "out.json"
    save_json(path, {"a": [1, 2.5]})
    assert path.read_text() == json.dumps({"a": [1, 2.5]}, indent=1) + "\n"
    assert [file.name for file in path.parent.iterdir()] == ["out.json"]


def test_load_json_names_a_corrupt_file(tmp_path):
    cache, _ = _truncated_cache(tmp_path)
    with pytest.raises(CorruptJSONError, match=re.escape(f"{cache} is not valid JSON")):
        load_json(cache)
    cache.write_text("[1, 2]")
    with pytest.raises(CorruptJSONError, match=re.escape(f"{cache} holds a JSON list, not an object")):
        load_json(cache)
    assert load_json(tmp_path / "missing.json") == {}


def test_a_finished_run_survives_a_corrupt_cache(tmp_path):
    cache, corrupt_text = _truncated_cache(tmp_path)
    runs = [GridRun("square/3", "square 3", _square, (3,))]
    with tqdm(disable=True) as progress, pytest.warns(UserWarning, match="not valid JSON") as warned:
        assert run_grid(runs, cache, progress) == []
    (aside,) = tmp_path.glob("runs.json.corrupt-*")
    message = str(warned[0].message)
    assert str(cache) in message and str(aside) in message
    # The finished run is in the fresh cache, the corrupt file's text is kept as it was beside it.
    assert load_json(cache) == {"square/3": {"square": 9}}
    assert aside.read_text() == corrupt_text
    # A sound cache merges as before.
    merge_json(cache, {"square/4": {"square": 16}})
    assert set(load_json(cache)) == {"square/3", "square/4"}


def test_a_permanent_run_error_is_not_retried(tmp_path, capsys):
    runs = [GridRun("refused", "refused", _refuse, ())]
    with tqdm(total=1, disable=True) as progress:
        assert [run.key for run in run_grid(runs, tmp_path / "runs.json", progress)] == ["refused"]
    out = capsys.readouterr().out
    assert "refused failed (attempt 1 of 2, giving up)" in out and "attempt 2" not in out
