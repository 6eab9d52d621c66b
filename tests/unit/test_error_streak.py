"""ray.max_error_streak: which failures count as unexpected, and when the driver's streak stops a run.

The reasons are made by the real code paths (a model call, map_rows, the writer's wording), not
written out by hand, so a change of wording there shows up here."""

import numpy as np
import pytest

from operators.stages.base import RowError, is_unexpected, map_rows, object_column, unexpected_reason
from operators.stages.models import build_stage
from pipeline import runner
from pipeline.config import RunConfig


def _images(n: int) -> dict:
    return {
        "image_id": np.array([f"d/{i}" for i in range(n)], dtype=object),
        "image": object_column([np.zeros((8, 8, 3), np.uint8)] * n),
        "error": np.array([""] * n, dtype=object),
    }


def test_a_model_that_fails_every_call_gives_unexpected_reasons(monkeypatch):
    # As a GPU left in an error state: every call, and every image retried alone, raises.
    monkeypatch.setenv("LIFT3D_TEST_FAULT", "CUDA error: an illegal memory access was encountered")
    stage = build_stage("metric_depth", {"backend": "crashtest", "options": {"raise_env": "LIFT3D_TEST_FAULT"}})
    out = stage(_images(3))
    fault = "metric_depth: unexpected RuntimeError: CUDA error: an illegal memory access was encountered"
    assert list(out["error"]) == [fault] * 3
    assert all(is_unexpected(e) for e in out["error"])
    monkeypatch.delenv("LIFT3D_TEST_FAULT")
    assert list(stage(_images(2))["error"]) == ["", ""]  # the fault went, the same stage lifts


def test_an_image_s_own_fault_is_expected_even_where_its_type_is_named():
    def one(i):
        if i == 0:
            raise RowError("model output depth has no finite valid pixel")
        return {"v": 1.0}

    out = map_rows(_images(2), {"v": lambda: np.nan}, one, "metric_depth")
    assert not is_unexpected(out["error"][0])
    # ...and so is a model call's, one image at a time (it used to read `stage: RowError: ...`).
    stage = build_stage("metric_depth", {"backend": "crashtest"})
    stage.model.infer = lambda images, Ks: (_ for _ in ()).throw(RowError("no usable depth"))
    assert list(stage(_images(2))["error"]) == ["metric_depth: no usable depth"] * 2
    for expected in (
        "fetch: missing file /data/a.jpg",
        "decode: not a decodable image (UnidentifiedImageError: cannot identify image file)",
        "lift: no valid points left after filtering",
        "gravity: PerspectiveFields output unusable: ValueError: nan",
        "lift: unexpectedly few points",  # the mark is the word and a space, then the type
        "",
        None,
    ):
        assert not is_unexpected(expected), expected
    assert is_unexpected(unexpected_reason("write", OSError(28, "No space left on device")))


def test_an_exception_class_of_any_name_is_unexpected():
    """cv2.error's class name is lowercase: read off `stage: Name: ` text, a bug raising it on every
    image was not counted (QA). The type is qualified by its module unless a builtin."""
    import cv2

    try:
        cv2.resize(np.zeros((0, 0), np.uint8), (4, 4))
    except cv2.error as e:
        reason = unexpected_reason("lift", e)
    assert reason.startswith("lift: unexpected cv2.error: ") and is_unexpected(reason)
    assert unexpected_reason("lift", KeyError("K")) == "lift: unexpected KeyError: 'K'"
    assert unexpected_reason("fit", np.linalg.LinAlgError("singular")).startswith(
        "fit: unexpected numpy.linalg.LinAlgError: singular"
    )


def _streak(limit: int, events) -> runner._Streak:
    s = runner._Streak(limit)
    for status, reason in events:
        s.see(status, reason)
    return s


BUG = "lift: unexpected KeyError: 'K'"
MISSING = "fetch: missing file /data/x.jpg"
DIED = f"metric_depth: {runner.CRASHED} 2 times on this image (a crash, the OOM killer, ...)"


def test_the_streak_counts_unexpected_failures_since_the_last_lifted_image():
    assert _streak(3, [("failed", BUG)] * 3).tripped()
    assert not _streak(3, [("failed", BUG)] * 2 + [("ok", None), ("failed", BUG)]).tripped()  # a lift resets it
    # Bad files between them neither count nor break the streak: a bug can hide between them.
    s = _streak(3, [("failed", BUG), ("failed", MISSING), ("failed", MISSING), ("failed", BUG), ("failed", DIED)])
    assert s.tripped() and s.n == 3
    assert not _streak(3, [("failed", MISSING)] * 100).tripped()
    assert not _streak(0, [("failed", BUG)] * 10_000).tripped()  # 0: never
    msg = s.message()
    assert "3 images failed unexpectedly" in msg and runner.CRASHED in msg
    assert "×2: lift: unexpected KeyError: 'K'" in msg
    assert "--retry-failed" in msg and "ray.max_error_streak=0" in msg


def test_the_streak_limit_is_checked_and_not_hashed():
    from pipeline.config import config_hash

    stages = {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "fake"}}
    raw = {"source": {"type": "folder", "path": "imgs"}, "output": "out", "stages": stages}
    assert RunConfig.model_validate(raw).ray.max_error_streak == 1000
    with pytest.raises(ValueError, match="max_error_streak"):
        RunConfig.model_validate({**raw, "ray": {"max_error_streak": -1}})
    tuned = RunConfig.model_validate({**raw, "ray": {"max_error_streak": 0}})
    assert config_hash(tuned) == config_hash(RunConfig.model_validate(raw))  # a resume may change it


def test_a_run_that_stops_early_ends_its_source():
    """The driver's loop stops early (the streak, a stall, a stop request) while its helper thread is
    blocked on a full queue: the source is closed, as Ray Data's execution must be (left running,
    it went on lifting images into the root behind the caller's back)."""
    import threading
    import time

    closed = threading.Event()
    made: list[int] = []

    class Batches:  # an iterable whose iterator is a generator, as ds.iter_batches gives
        def __iter__(self):
            try:
                for i in range(1000):
                    made.append(i)
                    yield i
            finally:
                closed.set()

    ended = threading.Event()
    results = runner._watch(Batches(), timeout_s=60, ended=ended)
    assert next(results) == 0
    time.sleep(4 * runner.POLL_S)  # the helper fills the queue and waits
    assert not ended.is_set()
    results.close()
    assert ended.wait(10 * runner.POLL_S) and closed.is_set()  # ended: set after the source was closed
    assert len(made) <= 6  # the one taken, four queued, one waiting: nothing after the stop


def test_no_expected_reason_begins_with_the_mark():
    """The contract is_unexpected relies on: no RowError, GeometryError or per-image reason that lift3d
    writes begins with "unexpected " (read off the code, where they are written)."""
    import re
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    pattern = re.compile(
        r"""(?:RowError|GeometryError|SourceError)\(\s*f?["']unexpected|errors?\[i\] = f?["'][^"']*: unexpected"""
    )
    hits = [
        f"{p.relative_to(repo)}:{n}"
        for p in [*repo.glob("operators/**/*.py"), *repo.glob("pipeline/**/*.py")]
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert hits == []
