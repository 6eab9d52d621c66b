"""Commit log (manifest) semantics on local disk, fsspec memory and a real S3 server (moto)."""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np
import pyarrow as pa
import pytest

from pipeline.commits import MARKER_SCHEMA, CommitLog, batch_key, bench_load
from pipeline.storage import open_root
from pipeline.writer import load_scene, read_index, scene_dir, write_index_part, write_scene


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture
def root(any_root):
    """The same Root API on three real backends (tests/conftest.py)."""
    return any_root


def ok(image_id, attempts=1):
    return {"image_id": image_id, "status": "ok", "reason": None, "attempts": attempts}


def bad(image_id, reason, attempts=1):
    return {"image_id": image_id, "status": "failed", "reason": reason, "attempts": attempts}


def tiny_scene(image_id: str, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    n = 8
    return {
        "image_id": image_id,
        "coord": rng.normal(size=(n, 3)).astype(np.float32),
        "color": rng.integers(0, 256, (n, 3), dtype=np.uint8),
        "normal": np.tile(np.float32([0, 0, 1]), (n, 1)),
        "segment": np.full(n, -1, np.int32),
        "instance": np.full(n, -1, np.int32),
        "depth_mm": rng.integers(1, 5000, (4, 5), dtype=np.uint16),
        "camera": {"K": np.eye(3).tolist(), "scale": 1.0},
        "objects": [],
        "summary": {"seed": seed},
    }


# ----------------------------------------------------------------------------- batch_key
def test_batch_key_is_a_deterministic_function_of_the_id_set():
    k = batch_key(["b", "a", "c"])
    assert k == batch_key(["c", "b", "a"]) == batch_key(["a", "a", "b", "c"])
    assert len(k) == 40 and all(ch in "0123456789abcdef" for ch in k)
    assert k != batch_key(["a", "b"])
    # Ids containing the characters a naive join would use cannot alias two batches.
    assert batch_key(["a\nb"]) != batch_key(["a", "b"])
    assert batch_key(["ab"]) != batch_key(["a", "b"])
    assert batch_key(["a,b"]) != batch_key(["a", "b"])


def test_batch_key_attempt_separates_a_retry_of_the_same_batch():
    ids = ["x", "y"]
    assert batch_key(ids, attempt=1) == batch_key(ids)
    assert batch_key(ids, attempt=2) not in (batch_key(ids), batch_key(ids, attempt=3))
    for wrong in (0, -1, 1.5):
        with pytest.raises(ValueError):
            batch_key(ids, attempt=wrong)
    with pytest.raises(ValueError):
        batch_key([])
    with pytest.raises(ValueError):
        batch_key(["a", 3])


# ----------------------------------------------------------------------------- commit / load
def test_commit_and_load_ok_and_failed(root):
    log = CommitLog(root)
    assert log.load().done == set() and log.load().n_markers == 0
    k1 = batch_key(["a", "b", "c"])
    assert log.commit(k1, [ok("a"), ok("b"), bad("c", "decode: truncated JPEG")]) is True
    k2 = batch_key(["d", "e"])
    assert log.commit(k2, [bad("d", "decode: truncated JPEG"), bad("e", "metric_depth: CUDA OOM")]) is True
    state = log.load()
    assert state.done == {"a", "b"}
    assert state.failed == {"c": "decode: truncated JPEG", "d": "decode: truncated JPEG", "e": "metric_depth: CUDA OOM"}
    assert state.reason_counts == {"decode: truncated JPEG": 2, "metric_depth: CUDA OOM": 1}
    assert state.n_markers == 2
    assert state.status_of("a") == "ok" and state.status_of("c") == "failed" and state.status_of("z") is None
    assert state.attempts == {"a": 1, "b": 1, "c": 1, "d": 1, "e": 1}
    assert sorted(root.list("_commits")) == sorted([f"_commits/{k1}.parquet", f"_commits/{k2}.parquet"])
    assert log.committed_keys() == {k1, k2} and log.keys() == sorted([k1, k2])


def test_a_retried_task_cannot_commit_twice(root):
    log = CommitLog(root)
    key = batch_key(["a", "b"])
    assert log.commit(key, [ok("a"), bad("b", "lift: no valid depth")]) is True
    # The retried task reaches the same key; whatever it says, the first commit stands.
    assert log.commit(key, [ok("a"), ok("b")]) is False
    state = log.load()
    assert state.done == {"a"} and state.failed == {"b": "lift: no valid depth"}
    assert log.read_table().num_rows == 2


def test_commit_race_local_exactly_one_marker(tmp_path):
    log = CommitLog(tmp_path / "out")
    key = batch_key([f"img{i}" for i in range(50)])
    results, barrier = [], threading.Barrier(6)

    def contend(w: int) -> None:
        barrier.wait()
        status = "ok" if w % 2 == 0 else "failed"
        recs = [{"image_id": f"img{i}", "status": status, "reason": f"writer {w}", "attempts": 1} for i in range(50)]
        results.append((w, log.commit(key, recs)))

    threads = [threading.Thread(target=contend, args=(w,)) for w in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    winners = [w for w, won in results if won]
    assert len(winners) == 1
    table = log.read_table()
    assert table.num_rows == 50 and set(table["reason"].to_pylist()) == {f"writer {winners[0]}"}


def test_retry_after_failure_ok_wins_and_latest_attempt_is_kept(root):
    log = CommitLog(root)
    first = ["a", "b", "c"]
    log.commit(batch_key(first), [bad("a", "metric_depth: CUDA OOM"), bad("b", "decode: bad"), ok("c")])
    # A --retry-failed run: a succeeds on attempt 2; b fails again with a new reason.
    retry = ["a", "b"]
    k2 = batch_key(retry, attempt=2)
    assert k2 != batch_key(retry)
    assert log.commit(k2, [ok("a", attempts=2), bad("b", "decode: still bad", attempts=2)])
    state = log.load()
    assert state.done == {"a", "c"}
    assert state.failed == {"b": "decode: still bad"}
    assert state.attempts == {"a": 2, "b": 2, "c": 1}
    # Even a stray later failure of an id that once succeeded does not undo the success.
    log.commit(batch_key(["a"], attempt=3), [bad("a", "late", attempts=3)])
    state = log.load()
    assert "a" in state.done and "a" not in state.failed and state.attempts["a"] == 3


def test_latest_failure_reason_wins_by_attempts_then_time(tmp_path):
    log = CommitLog(tmp_path / "out")
    log.commit("k-late", [bad("x", "attempt 2 reason", attempts=2)])
    time.sleep(0.01)
    log.commit("k-early", [bad("x", "attempt 1 reason", attempts=1)])  # written later, older attempt
    assert log.load().failed == {"x": "attempt 2 reason"}
    time.sleep(0.01)
    log.commit("k-same", [bad("x", "attempt 2, later commit", attempts=2)])
    assert log.load().failed == {"x": "attempt 2, later commit"}


def test_resume_skip_sets(root):
    log = CommitLog(root)
    log.commit("k1", [ok("a"), ok("b"), bad("c", "decode: bad")])
    log.commit("k2", [bad("d", "gravity: no horizon")])
    state = log.load()
    assert state.ids_to_skip(retry_failed=False) == {"a", "b", "c", "d"}
    assert state.ids_to_skip(retry_failed=True) == {"a", "b"}
    source = ["a", "b", "c", "d", "e"]
    assert [i for i in source if i not in state.ids_to_skip(False)] == ["e"]
    assert [i for i in source if i not in state.ids_to_skip(True)] == ["c", "d", "e"]


@pytest.mark.parametrize(
    "key, records, message",
    [
        ("k", [], "no records"),
        ("k", [ok("a"), ok("a")], "duplicate"),
        ("k", [{"image_id": "a", "status": "done"}], "status"),
        ("k", [{"image_id": "a", "status": "failed"}], "reason"),
        ("k", [bad("a", "")], "reason"),
        ("k", [ok("a", attempts=0)], "attempts"),
        ("k", [{"image_id": "", "status": "ok"}], "non-empty"),
        ("k", [{"status": "ok"}], "lacks"),
        ("k", [{"image_id": 5, "status": "ok"}], "wrongly typed"),
        ("k", ["not a dict"], "expected a dict"),
        ("../escape", [ok("a")], "commit key"),
        ("a/b", [ok("a")], "commit key"),
        (".hidden", [ok("a")], "commit key"),
        ("compacted-x", [ok("a")], "reserved"),
    ],
)
def test_invalid_commits_are_refused_and_write_nothing(key, records, message, tmp_path):
    log = CommitLog(tmp_path / "out")
    with pytest.raises(ValueError, match=message):
        log.commit(key, records)
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").rglob("*")) == []


def test_hidden_temp_files_are_not_markers_and_corrupt_markers_are_errors(tmp_path):
    log = CommitLog(tmp_path / "out")
    log.commit("k1", [ok("a")])
    # What a kill in the middle of a local marker write leaves: a hidden temp file.
    (tmp_path / "out" / "_commits" / ".k2.parquet.abc123.tmp").write_bytes(b"PAR1 half")
    assert log.load().done == {"a"} and log.load().n_markers == 1
    (tmp_path / "out" / "_commits" / "k3.parquet").write_bytes(b"not parquet at all")
    with pytest.raises(ValueError, match="unreadable") as e:
        log.load()
    # It names the file and what to do (QA: every command stopped with no advice).
    assert str(e.value).startswith(f"{tmp_path / 'out' / '_commits' / 'k3.parquet'} is unreadable")
    assert "move it out of _commits/" in str(e.value) and "the next run lifts them again" in str(e.value)
    (tmp_path / "out" / "_commits" / "k3.parquet").rename(tmp_path / "k3.parquet")
    assert log.load().done == {"a"}


def test_marker_schema_on_disk(root):
    log = CommitLog(root)
    log.commit("k1", [ok("a"), bad("b", "r")])
    t = log.read_table()
    assert t.schema.equals(MARKER_SCHEMA, check_metadata=False)
    assert t["key"].to_pylist() == ["k1", "k1"]
    assert t["committed_at"].type == pa.timestamp("ms", tz="UTC")


# ----------------------------------------------------------------------------- compaction
def test_compaction_keeps_every_commit(root):
    log = CommitLog(root)
    keys = []
    for b in range(12):
        ids = [f"img{b}-{i}" for i in range(5)]
        recs = [ok(i) for i in ids[:-1]] + [bad(ids[-1], f"reason {b % 3}")]
        keys.append(batch_key(ids))
        log.commit(keys[-1], recs)
    before = log.load()
    result = log.compact()
    assert result["files_in"] == 12 and result["rows"] == 60
    assert log.marker_files() == [result["compacted"]]
    after = log.load()
    assert after.done == before.done and after.failed == before.failed and after.attempts == before.attempts
    assert log.committed_keys() == set(keys)
    # New commits after compaction add up; compacting again folds everything into one file.
    log.commit("late", [ok("late-1")])
    assert log.load().done == before.done | {"late-1"}
    again = log.compact()
    assert len(log.marker_files()) == 1 and again["rows"] == 61
    assert log.load().done == before.done | {"late-1"}
    assert log.compact()["compacted"] is None  # a single file: nothing to do


def test_a_retry_after_compaction_only_duplicates_harmlessly(tmp_path):
    log = CommitLog(tmp_path / "out")
    key = batch_key(["a", "b"])
    log.commit(key, [ok("a"), bad("b", "r1")])
    log.commit("other", [ok("c")])
    log.compact()
    # The marker is gone, so a late retry of the task writes it again.
    assert log.commit(key, [ok("a"), bad("b", "r1")]) is True
    state = log.load()
    assert state.done == {"a", "c"} and state.failed == {"b": "r1"}


def test_load_survives_a_compaction_between_listing_and_reading(tmp_path, monkeypatch):
    log = CommitLog(tmp_path / "out")
    for b in range(4):
        log.commit(f"k{b}", [ok(f"i{b}")])
    real_read = CommitLog.read_table
    calls = {"n": 0}

    def read_after_compaction(self, columns=None, paths=None):
        if self is log:  # the compactor below is another process's CommitLog
            calls["n"] += 1
            if calls["n"] == 1:  # our first read races a compaction that removes what we listed
                CommitLog(tmp_path / "out").compact()
        return real_read(self, columns, paths)

    monkeypatch.setattr(CommitLog, "read_table", read_after_compaction)
    assert log.load().done == {"i0", "i1", "i2", "i3"}
    assert calls["n"] == 2


# ----------------------------------------------------------------------------- resume, end to end
def test_kill_before_marker_means_not_done_and_rerun_does_not_duplicate(root):
    ids = ["coco/1.jpg", "coco/2.jpg", "../../evil"]
    key = batch_key(ids)
    # Attempt 1: scenes and index part written, then the task dies before its marker.
    rows = [write_scene(root, tiny_scene(i, seed=k)) for k, i in enumerate(ids)]
    write_index_part(root, rows, key)
    log = CommitLog(root)
    state = log.load()
    assert state.done == set() and state.ids_to_skip(False) == set()  # nothing counts as done
    assert read_index(root).num_rows == 0  # the orphan part is not reported
    files_before = root.list()
    # Attempt 2 (the resumed run): same deterministic paths, then the marker LAST.
    rows = [write_scene(root, tiny_scene(i, seed=k)) for k, i in enumerate(ids)]
    write_index_part(root, rows, key)
    assert log.commit(key, [ok(i) for i in ids])
    files_after = root.list()
    assert sorted(set(files_after) - set(files_before)) == [f"_commits/{key}.parquet"]
    assert log.load().done == set(ids)
    assert sorted(read_index(root)["image_id"].to_pylist()) == sorted(ids)
    for k, i in enumerate(ids):
        assert load_scene(root, i)["coord"].tobytes() == tiny_scene(i, seed=k)["coord"].tobytes()
        assert any(p.startswith(scene_dir(i) + "/") for p in files_after)


# ----------------------------------------------------------------------------- scale
def test_two_million_ids_load_correctly_and_fast_enough(capsys):
    """200 markers x 10 000 ids. Timing is printed, not asserted (shared CI machines vary)."""
    result = bench_load(2_000_000, n_markers=200)  # raises if the loaded counts are wrong
    assert result["n_ids"] == 2_000_000 and result["n_markers"] == 200
    with capsys.disabled():
        print(f"\n[commit log] {result}  (target: load of 2M ids well under 10 s)")
    if result["load_s"] > 10:
        # Informative only: a loaded machine can be slow; correctness was asserted above.
        print(f"WARNING: loading 2M committed ids took {result['load_s']} s", flush=True)


def test_bench_load_on_s3(s3_endpoint):
    bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
    opts = {"key": "testing", "secret": "testing", "client_kwargs": {"endpoint_url": s3_endpoint}}
    r = open_root(f"s3://{bucket}/run", opts)
    r.fs.mkdir(bucket)
    result = bench_load(20_000, n_markers=20, root=r, compact=True)
    assert result["n_markers"] == 20
    assert len(r.list("_commits")) == 1  # compacted into a single object
