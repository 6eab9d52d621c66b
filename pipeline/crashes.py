"""Images that kill their worker process in the task steps (fetch, decode, the cheap stages, lift + write).

A segfault in a native decoder or geometry library, or the OOM killer, ends the process without an
exception: nothing in the task can record the image. Ray Data retries a task whose worker died, for
ever (its tasks' `max_retries` is -1), so one such image held its batch in a loop of deaths to the
end of the job — every other batch finished, then the run sat until `ray.stall_timeout_s` called
it stalled — and every resume did the same.

`StepGuard.run_batch` breaks the loop as the model actors' `_ModelStage` does. Before a batch runs, a
crash record is written under the output root (`_crashes/`); it is removed when the batch finishes.
A record found on entry means an earlier attempt at this batch died with its worker: the batch then
runs image by image, each a batch of one row, the record naming the image in flight, so the image
that kills the worker is found and, after `max_crashes` deaths, recorded as failed while the others
are lifted (their rows run as before, each committed on its own when the steps end in the write).
The record lives in the output root, so this works whichever node the retry lands on.

Records are named by run (its id hashed), so no run reads another's: not a stopped job's (a user's
kill, a lost driver), whose batch is no death of this run's, nor a second driver's on the same root.
The end of a complete run removes the records older than its start
(runner.clear_stale_crash_records). A worker that dies with no image in flight (between the images
of a batch run one by one) more than `max_crashes` times ends the run with that said: nothing an
image did caused it, and retrying would not end.

One window is left: a worker that dies after a batch's record is removed but before its task returns
has the batch run whole again; where the steps end in the write, images committed one by one by the
isolation are then committed a second time in the batch's marker, with the same outcome (ok wins in
the commit log, the index drops the duplicate rows).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from operators.stages.base import PLACEHOLDER, object_column
from pipeline.commits import batch_key
from pipeline.storage import open_root

CRASH_DIR = "_crashes"
MAX_CRASHES = 2  # worker deaths on one image before it is recorded as failed
CRASHED = "the worker process died"  # how an image that kept killing its worker is recorded
CAUSES = "a crash in native code, or the OOM killer"


def crash_record_key(name: str, run: str, ids: list[str]) -> str:
    """Where the crash record of a batch of these ids lives: named by its steps or stage, its run (the
    journal's path, hashed: no run reads another's record) and its ids."""
    return f"{CRASH_DIR}/{name}-{hashlib.sha1(run.encode()).hexdigest()[:12]}-{batch_key(ids)}.json"


def read_crash_record(root, key: str) -> dict | None:
    """The record at key, or None (none there, or a torn or foreign file: not one this version wrote)."""
    try:
        record = json.loads(root.read_bytes(key))
    except (FileNotFoundError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def write_crash_record(root, key: str, record: dict) -> None:
    """record, stamped with its write time ("t"), at key (the task steps' guard and the model stages')."""
    data = json.dumps({**record, "t": time.time()}).encode()
    try:
        root.write_bytes_atomic(key, data)
    except FileNotFoundError:  # the folder removed between its making and the write (another run's end)
        root.write_bytes_atomic(key, data)


def rows_of(batch: dict, rows: list[int]) -> dict:
    """The batch of only these rows (every column indexed; numpy batches of Ray Data)."""
    idx = np.asarray(rows, dtype=np.int64)
    return {c: v[idx] for c, v in batch.items()}


def _column(parts: list) -> np.ndarray:
    """One column from the parts of several sub-batches, in their order: concatenated where every part
    is an array of one kind and element shape (numbers, text, fixed-size maps), else an object column
    of the elements (maps of different sizes)."""
    first = parts[0]
    kind, shape = (first.dtype.kind, first.shape[1:]) if isinstance(first, np.ndarray) else (None, None)
    if kind not in (None, "O") and all(
        isinstance(p, np.ndarray) and p.dtype.kind == kind and p.shape[1:] == shape for p in parts
    ):
        return np.concatenate(parts)
    return object_column([x for p in parts for x in p])


def stage_placeholder(column: str) -> object:
    """The value a failed row takes in a column (operators.stages.base.PLACEHOLDER, else "")."""
    return PLACEHOLDER.get(column, lambda: "")()


def merge_rows(
    parts: list[tuple[list[int], dict]], n: int, placeholder: Callable[[str], object] = stage_placeholder
) -> dict:
    """The batch of n rows made of sub-batch outputs (rows, out), each row back at its index. A column
    some outputs lack takes placeholder(column) in their rows."""
    order = [i for rows, _ in parts for i in rows]
    if sorted(order) != list(range(n)):
        raise ValueError(f"merge_rows: the parts' rows {sorted(order)} are not 0..{n - 1}")
    columns = list(dict.fromkeys(c for _, out in parts for c in out))
    inverse = np.argsort(np.asarray(order, dtype=np.int64), kind="stable")
    merged = {}
    for c in columns:
        pieces = []
        for rows, out in parts:
            if c in out:
                pieces.append(out[c])
            else:
                pieces.append(object_column([placeholder(c) for _ in rows]))
        merged[c] = _column(pieces)[inverse]
    return merged


class StrayDeaths(RuntimeError):
    """The worker died more than max_crashes times while no image was in flight."""


@dataclass(frozen=True)
class StepGuard:
    """Crash isolation for one map_batches of task steps (module doc). name: the steps, as the failure
    reasons and record names say them (`fetch+decode+lift`); run: the run's id (its journal's path),
    in the records' names, so that no run reads another's."""

    name: str
    output: str
    storage_options: dict
    retry_s: float | None
    run: str
    max_crashes: int = MAX_CRASHES

    def record_key(self, ids: list[str]) -> str:
        return crash_record_key(self.name, self.run, ids)

    def run_batch(
        self,
        batch: dict,
        apply: Callable[[dict], dict],
        committed: Callable[[dict], dict | None] | None = None,
        placeholder: Callable[[str], object] = stage_placeholder,
    ) -> dict:
        """apply(batch) under the guard. committed(sub): the result of rows committed already (a worker
        that died after their commit marker), else None; placeholder(column): the value of a column for
        rows whose output lacks it."""
        ids = [str(x) for x in batch["image_id"]]
        if not ids:
            return apply(batch)
        root = open_root(self.output, self.storage_options, self.retry_s)
        key = self.record_key(ids)
        record = read_crash_record(root, key)
        if record is None:
            write_crash_record(root, key, {"mode": "batch"})
            out = apply(batch)
        elif (out := committed(batch) if committed is not None else None) is None:
            out = self._isolate(root, key, record, batch, ids, (apply, committed), placeholder)
        root.remove_many([key])
        return out

    def _isolate(self, root, key: str, record: dict, batch: dict, ids: list[str], steps: tuple, placeholder) -> dict:
        apply, committed = steps
        crashes: dict[str, int] = {str(k): int(v) for k, v in dict(record.get("crashes") or {}).items()}
        stray = int(record.get("stray", 0))
        if record.get("mode") == "single" and record.get("in_flight"):
            crashes[record["in_flight"]] = crashes.get(record["in_flight"], 0) + 1
        elif record.get("mode") == "rest":
            stray += 1
        if stray > self.max_crashes:
            raise StrayDeaths(
                f"task steps {self.name}: the worker process died {stray} times with no image in flight (between "
                "the images of a batch run one by one); no image caused it, so retrying would not end. Look for the "
                "cause in the workers' logs (the OOM killer, a full disk), then run the same command again: "
                "committed images are kept."
            )
        # Until a row is in flight, a death is no image's (committed() reads markers, merging the rows).
        write_crash_record(root, key, {"mode": "rest", "crashes": crashes, "stray": stray})
        errors = batch.get("error")
        errs = ["" if errors is None or not errors[i] else str(errors[i]) for i in range(len(ids))]
        parts, rest = [], []
        for i, iid in enumerate(ids):
            if errs[i]:
                rest.append(i)
                continue
            sub = rows_of(batch, [i])
            # committed by an attempt that died after it (before its crash count: it was in flight then)
            done = committed(sub) if committed is not None else None
            if done is None and crashes.get(iid, 0) >= self.max_crashes:
                errs[i] = (
                    f"task steps {self.name}: {CRASHED} {crashes[iid]} times with this image alone and once with its "
                    f"batch ({CAUSES})"
                )
                rest.append(i)
                continue
            if done is None:
                write_crash_record(root, key, {"mode": "single", "in_flight": iid, "crashes": crashes, "stray": stray})
                done = apply(sub)
                write_crash_record(root, key, {"mode": "rest", "crashes": crashes, "stray": stray})
            parts.append(([i], done))
        if rest:  # failed rows, upstream or here: the steps pass them through (and the write records them)
            sub = rows_of(batch, rest)
            sub["error"] = np.array([errs[i] for i in rest], dtype=object)
            done = committed(sub) if committed is not None else None
            parts.append((rest, apply(sub) if done is None else done))
        return merge_rows(parts, len(ids), placeholder)
