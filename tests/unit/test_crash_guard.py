"""pipeline/crashes.py: an image that kills its worker in the task steps is found and recorded as
failed; the batch's other rows come back whole, in order.

Each attempt runs in a forked child that really dies (os._exit, as a segfault would end it), and the
test runs the next attempt as Ray's retry of the task would: a fresh process, the same batch, the
output root on disk between them."""

import json
import multiprocessing as mp
import os
import time

import numpy as np
import pytest

from pipeline.crashes import CRASH_DIR, CRASHED, StepGuard, StrayDeaths, merge_rows, rows_of
from pipeline.storage import open_root

_fork = mp.get_context("fork")


def _attempt(guard, batch, apply, committed=None):
    """One try of guard.run in a fresh process: its output, or None when the process died."""
    recv, send = _fork.Pipe(duplex=False)

    def child():
        try:
            out = guard.run_batch(batch, apply, committed)
            send.send(("ok", out))
        except Exception as e:  # noqa: BLE001 — handed back to the test
            send.send(("raised", e))
        os._exit(0)

    p = _fork.Process(target=child)
    p.start()
    p.join(60)
    got = recv.recv() if recv.poll() else None
    if p.exitcode != 0 or got is None:
        return None
    kind, value = got
    if kind == "raised":
        raise value
    return value


def _until_done(guard, batch, apply, committed=None, most=20):
    """Attempts until one returns: (its output, how many attempts)."""
    for n in range(1, most + 1):
        out = _attempt(guard, batch, apply, committed)
        if out is not None:
            return out, n
    raise AssertionError(f"no attempt of {most} returned")


def _batch(ids, errors=None):
    n = len(ids)
    return {
        "image_id": np.array(ids, dtype=object),
        "error": np.array(errors or [""] * n, dtype=object),
        "value": np.arange(n, dtype=np.int64) * 10,
    }


def _killer(kill: set, calls_file=None):
    """A step that dies on the rows it is told to, and otherwise adds a fixed-shape and a
    variable-shape column (as decode adds K and the image)."""

    def apply(b):
        if calls_file is not None:
            with open(calls_file, "a") as f:
                f.write(json.dumps([str(x) for x in b["image_id"]]) + "\n")
        live = [str(i) for i, e in zip(b["image_id"], b["error"], strict=True) if not e]
        if kill & set(live):
            os._exit(17)  # no exception, no cleanup
        out = dict(b)
        out["K"] = np.stack([np.eye(3) * (v + 1) for v in b["value"]])
        image = np.empty(len(b["value"]), dtype=object)
        for j, v in enumerate(b["value"]):
            image[j] = np.full((int(v) // 10 + 1, 2), v, np.uint8)  # a size of its own per row
        out["image"] = image
        return out

    return apply


def _guard(tmp_path, run="_runs/run-1.json"):
    return StepGuard("fetch+decode", str(tmp_path), {}, None, run)


CRASH_REASON = (
    f"task steps fetch+decode: {CRASHED} 2 times with this image alone and once with its batch (a crash in native "
    "code, or the OOM killer)"
)


def test_an_image_that_kills_its_worker_fails_alone_after_two_deaths(tmp_path):
    ids = ["a", "b", "c", "d", "e"]
    out, attempts = _until_done(_guard(tmp_path), _batch(ids), _killer({"c"}))
    # the batch died whole once, then "c" twice in flight; the fourth attempt records it
    assert attempts == 4
    assert list(out["image_id"]) == ids  # back in the batch's order
    assert list(out["error"]) == [
        "",
        "",
        CRASH_REASON,
        "",
        "",
    ]
    assert list(out["value"]) == [0, 10, 20, 30, 40]
    assert out["K"].shape == (5, 3, 3) and out["K"].dtype == np.float64  # fixed-shape: one array again
    np.testing.assert_array_equal(out["K"][4], np.eye(3) * 41)
    assert out["image"].dtype == object and [im.shape[0] for im in out["image"]] == [1, 2, 3, 4, 5]
    assert not os.listdir(tmp_path / CRASH_DIR)  # the record goes with the batch


def test_two_bad_images_and_rows_failed_upstream(tmp_path):
    ids = ["a", "b", "c", "d"]
    batch = _batch(ids, errors=["", "fetch: missing file", "", ""])
    out, attempts = _until_done(_guard(tmp_path), batch, _killer({"a", "d"}))
    assert attempts == 1 + 2 + 2 + 1
    err = list(out["error"])
    assert CRASHED in err[0] and CRASHED in err[3]
    assert err[1] == "fetch: missing file" and err[2] == ""
    assert list(out["image_id"]) == ids


def test_a_batch_that_never_dies_runs_once_whole(tmp_path):
    calls = tmp_path / "calls.jsonl"
    out, attempts = _until_done(_guard(tmp_path / "out"), _batch(["a", "b"]), _killer(set(), str(calls)))
    assert attempts == 1
    assert calls.read_text().splitlines() == [json.dumps(["a", "b"])]
    assert list(out["error"]) == ["", ""]


def test_another_runs_record_is_not_read(tmp_path):
    """Records are named by run: a stopped job's (or a second driver's) record of the same batch is not a
    death of this run's, so its in-flight image is not counted and the batch runs whole."""
    ids = ["a", "b"]
    root = open_root(str(tmp_path / "out"))
    old = _guard(tmp_path / "out", run="_runs/stopped.json")
    stopped = {"mode": "single", "in_flight": "a", "crashes": {"a": 1}, "t": time.time()}
    root.write_bytes_atomic(old.record_key(ids), json.dumps(stopped).encode())
    calls = tmp_path / "calls.jsonl"
    out, attempts = _until_done(_guard(tmp_path / "out"), _batch(ids), _killer(set(), str(calls)))
    assert attempts == 1 and list(out["error"]) == ["", ""]
    assert calls.read_text().splitlines() == [json.dumps(ids)]  # whole, not one by one
    assert root.exists(old.record_key(ids))  # the other run's record is its own to remove
    # this run's own record of a death: the batch then runs image by image
    root.write_bytes_atomic(_guard(tmp_path / "out").record_key(ids), json.dumps({"mode": "batch", "t": 1}).encode())
    calls.unlink()
    _until_done(_guard(tmp_path / "out"), _batch(ids), _killer(set(), str(calls)))
    assert calls.read_text().splitlines() == [json.dumps(["a"]), json.dumps(["b"])]


def test_a_row_committed_before_its_worker_died_is_not_charged_with_the_death(tmp_path):
    """The worker died after row a's commit marker, with a still named in flight: the retry finds a
    committed and reports it, even at the crash limit, instead of recording it failed a second time."""
    ids = ["a", "b"]
    guard = _guard(tmp_path)
    died = {"mode": "single", "in_flight": "a", "crashes": {"a": 1}, "t": time.time()}
    open_root(str(tmp_path)).write_bytes_atomic(guard.record_key(ids), json.dumps(died).encode())
    calls = tmp_path / "calls.jsonl"

    def committed(sub):
        if [str(x) for x in sub["image_id"]] == ["a"]:
            return {"image_id": np.array(["a"], dtype=object), "error": np.array([""], dtype=object)}
        return None

    out, attempts = _until_done(guard, _batch(ids), _killer(set(), str(calls)), committed=committed)
    assert attempts == 1 and list(out["error"]) == ["", ""]
    assert calls.read_text().splitlines() == [json.dumps(["b"])]  # a was not run again


def test_a_batch_committed_before_its_worker_died_is_not_run_again(tmp_path):
    calls = tmp_path / "calls.jsonl"
    root = open_root(str(tmp_path / "out"))
    key = _guard(tmp_path / "out").record_key(["a", "b"])
    root.write_bytes_atomic(key, json.dumps({"mode": "batch", "t": time.time()}).encode())
    done = {"image_id": np.array(["a", "b"], dtype=object), "status": np.array(["ok", "ok"], dtype=object)}
    out, _ = _until_done(
        _guard(tmp_path / "out"), _batch(["a", "b"]), _killer(set(), str(calls)), committed=lambda b: done
    )
    assert list(out["status"]) == ["ok", "ok"] and not calls.exists()
    assert not root.exists(key)


def test_deaths_with_no_image_in_flight_end_the_run_with_the_cause(tmp_path):
    """A worker that dies while only failed rows are in its sub-batch (committing them) was not
    killed by an image: after max_crashes such deaths the guard says so instead of retrying for ever."""

    def dies_on_failed_rows(b):
        if all(b["error"]):
            os._exit(17)
        return dict(b)

    batch = _batch(["a", "b"], errors=["fetch: missing file", ""])
    guard = _guard(tmp_path)
    key = guard.record_key(["a", "b"])  # the batch died whole once
    open_root(str(tmp_path)).write_bytes_atomic(key, json.dumps({"mode": "batch", "t": time.time()}).encode())
    with pytest.raises(StrayDeaths, match="died 3 times with no image in flight"):
        _until_done(guard, batch, dies_on_failed_rows)


def test_merge_rows_fills_a_column_some_parts_lack_and_checks_the_rows():
    parts = [
        ([1], {"image_id": np.array(["b"], dtype=object), "x": np.array([2.0])}),
        ([0, 2], {"image_id": np.array(["a", "c"], dtype=object)}),
    ]
    out = merge_rows(parts, 3, lambda c: -1.0)
    assert list(out["image_id"]) == ["a", "b", "c"]
    assert list(out["x"]) == [-1.0, 2.0, -1.0]
    with pytest.raises(ValueError, match="not 0..3"):
        merge_rows(parts, 4, lambda c: "")
    sub = rows_of({"v": np.arange(4), "o": np.array(["w", "x", "y", "z"], dtype=object)}, [3, 1])
    assert list(sub["v"]) == [3, 1] and list(sub["o"]) == ["z", "x"]


def test_a_model_stage_reads_only_its_own_runs_records(tmp_path):
    """A record a stopped job left for the batch that was in flight: the next run (after a resume its
    first batch is often that one) does not read it, so the image in flight at each stop is not charged
    with a crash; a record of its own run's is a death."""
    from pathlib import Path

    from pipeline.config import RunConfig
    from pipeline.crashes import crash_record_key
    from pipeline.demo import demo_config
    from pipeline.runner import _ModelStage, _stage_spec

    raw = demo_config(Path(tmp_path), tmp_path / "out")
    raw["stages"]["metric_depth"] = {"backend": "crashtest", "resources": {"num_cpus": 0.5, "concurrency": 1}}
    spec = _stage_spec(RunConfig.model_validate(raw).stages.metric_depth)
    actor = _ModelStage(["metric_depth"], [spec], str(tmp_path / "out"), {}, max_crashes=2, run_id="_runs/new.json")
    root = open_root(str(tmp_path / "out"))
    stopped = {"mode": "single", "in_flight": "a", "crashes": {"a": 1}, "t": time.time()}
    old_key = crash_record_key("metric_depth", "_runs/old.json", ["a", "b"])
    root.write_bytes_atomic(old_key, json.dumps(stopped).encode())
    batch = {"image_id": np.array(["a", "b"], dtype=object), "error": np.array(["", ""], dtype=object)}
    batch["image"] = np.empty(2, dtype=object)
    for i in range(2):
        batch["image"][i] = np.zeros((6, 8, 3), np.uint8)
    assert list(actor(dict(batch))["error"]) == ["", ""]
    assert root.exists(old_key)  # another run's, left for its end-of-run cleanup
    root.write_bytes_atomic(
        crash_record_key("metric_depth", "_runs/new.json", ["a", "b"]), json.dumps(stopped).encode()
    )
    errs = list(actor(dict(batch))["error"])
    assert (
        errs[1] == ""
        and errs[0] == f"metric_depth: {CRASHED} 2 times on this image (a crash in native code, or the OOM killer)"
    )
