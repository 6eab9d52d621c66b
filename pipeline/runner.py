"""Build and run the Ray Data job for a config: read → skip done → fetch → decode → stages →
lift + write + commit. The commit marker of a write task is written last, so a scene counts as
done only once its files are complete (see DESIGN.md, "Resume")."""

from __future__ import annotations

import contextlib
import copy
import difflib
import errno
import functools
import json
import os
import platform
import queue
import re
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from pydantic import TypeAdapter

from operators.stages.base import is_unexpected, unexpected_reason
from pipeline import heap
from pipeline.commits import COMMITS_DIR, CommitLog, batch_key
from pipeline.config import (
    SOURCE_PATH_FIELDS,
    TASK_BACKENDS,
    CocoSource,
    ConfigError,
    FolderSource,
    IndexSource,
    ManifestSource,
    RunConfig,
    Source,
    StageConfig,
    check_columns,
    config_differences,
    config_hash,
    read_columns,
    with_absolute_paths,
)
from pipeline.crashes import (
    CAUSES,
    CRASH_DIR,
    CRASHED,
    MAX_CRASHES,
    StepGuard,
    crash_record_key,
    read_crash_record,
    stage_placeholder,
    write_crash_record,
)
from pipeline.run_errors import shown
from pipeline.sources import (
    EXACT_URI,
    SourceError,
    check_categories,
    default_dataset,
    file_columns,
    load_source,
    manifest_categories,
    max_file_bytes,
    name_endings,
    probe_images,
    some_names,
)
from pipeline.splits import SPLITS_DIR
from pipeline.storage import (
    Root,
    is_store_error,
    normal_url,
    open_root,
    open_url,
    root_url_problem,
    transient_store_error,
    without_secrets,
)
from pipeline.writer import (
    CATEGORIES_FILE,
    INDEX_DIR,
    OUTPUTS_REV,
    RUN_JSON,
    SCENES_DIR,
    category_table,
    compact_index,
    index_part_path,
    no_run_json,
    read_categories,
    read_run_json,
    scrub_run_json,
    write_categories,
    write_index_part,
    write_run_json,
    write_scene,
    writer_tag,
)

STREAM_BUFFER_BLOCKS = 1024  # blocks a streaming task may yield ahead of the executor (build_dataset)
RESTART_MIN_IMAGES = 8  # a worker restarts itself only after this many images failed in its bad batches
RESTART_EXIT = 75  # a model worker that found itself broken exits with it (EX_TEMPFAIL), for Ray to restart
COMPACT_AT = 256  # marker files before the driver compacts them at the end of a run
STAGE_ORDER = ("intrinsics", "relative_depth", "metric_depth", "gravity", "box_masks")


@dataclass
class RunSummary:
    output: str
    config_hash: str
    total: int = 0
    skipped_done: int = 0
    ok: int = 0
    failed: int = 0
    failures: Counter = field(default_factory=Counter)
    wall_s: float = 0.0
    skipped_failed: int = 0  # of skipped_done: images recorded as failed by an earlier run
    done_elsewhere: int = 0  # of skipped_done: committed by another driver while this run lifted them
    failed_again: int = 0  # of failed: images an earlier run had recorded as failed (--retry-failed)
    unexpected: int = 0  # of failed: failures no rule foresaw (failed_unexpectedly)
    skipped_annotations: int = 0  # annotations this run's scenes left out (broken, unknown category)
    scenes_with_skipped: int = 0  # lifted scenes with one or more of them
    skipped_kinds: dict = field(default_factory=dict)  # reason_kinds' table of their reasons, unsorted
    left_by_limit: int = 0  # images to do that `limit` left for a later run

    def skip(self, reasons: list[str]) -> None:
        """Count the annotations one lifted scene left out, by the kind of their reasons."""
        self.skipped_annotations += len(reasons)
        self.scenes_with_skipped += 1
        _count_kinds(self.skipped_kinds, reasons)

    def skipped_counts(self) -> dict | None:
        """{annotations, scenes, kinds: reason_kinds (at most 10)} of the annotations this run's scenes
        left out (broken or of unknown categories: each scene's camera.json names them), or None."""
        if not self.skipped_annotations:
            return None
        kinds = sorted(self.skipped_kinds.items(), key=lambda kv: -kv[1]["n"])
        return {"annotations": self.skipped_annotations, "scenes": self.scenes_with_skipped, "kinds": dict(kinds[:10])}

    def line(self) -> str:
        rate = self.ok / self.wall_s if self.wall_s > 0 else 0.0
        n = self.skipped_failed
        earlier = f", {n} of them failed before (--retry-failed re-runs them)" if n else ""
        if self.done_elsewhere:
            earlier += f", {self.done_elsewhere} of them committed meanwhile by another run on this root"
        return (
            f"lifted {self.ok} scene(s), {self.failed} failed, {self.skipped_done} already done{earlier} "
            f"(of {self.total} in the source) in {self.wall_s:.1f}s"
            + (f" ({rate:.{1 if rate >= 1 else 2}f} images/s)" if self.ok else "")  # none lifted: no rate (QA)
            + f" → {self.output}"
            + (
                f"\n{self.left_by_limit} more to lift: `limit` stopped this run (rerun without it)"
                if self.left_by_limit
                else ""
            )
        )


def versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("lift3d", "ray", "numpy", "numba", "torch", "opencv-python-headless", "pyarrow", "pycocotools"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


# ------------------------------------------------------------------ batch functions (on workers)
def _fetch(
    batch: dict, storage_options: dict, base_dir: str | None, max_bytes: int, retry_s: float, file_columns: tuple
) -> dict:
    from pipeline.sources import fetch_batch

    return fetch_batch(batch, storage_options, base_dir, max_bytes, retry_s, file_columns)


def _decode(batch: dict, max_pixels: int, resize_above_pixels: int | None) -> dict:
    from operators.stages.decode import DecodeStage

    return DecodeStage(max_pixels, resize_above_pixels)(batch)


def _run_stage(batch: dict, name: str, spec: dict) -> dict:
    from operators.stages.models import build_stage

    return build_stage(name, spec)(batch)


def _run_steps(batch: dict, steps: list, guard: StepGuard | None = None, heap_keep_mib: int = 0) -> dict:
    """Consecutive task-based steps as one Ray Data task: the batch goes from one step to the next
    as the same numpy dict. Separate map_batches calls would be fused into one task too, but each
    converts its output back into an Arrow block and the next converts it out again. With a guard,
    an image that kills the worker is found and recorded as failed (pipeline/crashes.py).

    OpenCV sizes its thread pool to the machine, not to the task: a 1-CPU task then competes with
    its neighbours for every core. Ray sets OMP_NUM_THREADS to the task's CPUs; OpenCV follows it.
    heap_keep_mib: `ray.heap_keep_mib`, set on the worker's malloc (pipeline/heap.py).
    """
    import cv2

    cv2.setNumThreads(max(1, int(os.environ.get("OMP_NUM_THREADS") or 1)))
    heap.keep_freed(heap_keep_mib)

    def apply(b: dict) -> dict:
        for fn, kwargs in steps:
            b = fn(b, **kwargs)
        return b

    if guard is None:
        return apply(batch)
    last, kwargs = steps[-1]
    committed = functools.partial(_lift_committed, **kwargs) if last is _lift_write else None
    return guard.run_batch(batch, apply, committed)


def _start_stage(name: str, spec: dict):
    """build_stage in a model actor. Whatever stops a backend from starting (a model of the wrong kind,
    an option its model refuses, a file that is no model) is a BackendUnavailable, so the run ends
    with `a model stage could not start: <why>` (exit 1): as a ValueError the actor's death read as a
    bug of lift3d (exit 3, two tracebacks; QA). The actor's log keeps the traceback."""
    from operators.backends.base import BackendUnavailable
    from operators.stages.models import build_stage

    try:
        return build_stage(name, spec)
    except BackendUnavailable:
        raise
    except Exception as e:  # noqa: BLE001 — see the docstring
        text = " ".join(str(e).split()) or type(e).__name__
        if not isinstance(e, ValueError | TypeError):
            text = f"{type(e).__name__}: {text}"
        if not text.startswith(f"{name}:"):
            text = f"{name}: backend {spec.get('backend')!r} could not start: {text}"
        raise BackendUnavailable(text) from e


class _ModelStage:
    """Actor wrapper: builds the stage (loads weights) once per actor, and survives images that
    kill the worker process (a segfault in a model library, the OOM killer).

    Before a batch runs, a crash record is written under the output root; it is removed when the
    batch finishes. A record found on entry means an earlier attempt at this very batch died with
    its worker (Ray restarted the actor and retried the task): the batch then runs image by image,
    the record naming the image in flight, so the image that kills the worker is found and, after
    `max_crashes` deaths, recorded as failed while the others are lifted. The record lives in the
    output root, so this works whichever node the retry lands on.

    Records are named by run (pipeline/crashes.py): one left when the whole job is stopped (a user's
    kill, a lost driver) with the batch in flight is no death of the next run's, which would find it
    for the same first batch after a resume, run it image by image and charge the image in flight at
    each later stop with a crash (a stop in batch mode, then two with the same image in flight,
    recorded a healthy image as failed); the end of a complete run removes it
    (`clear_stale_crash_records`).

    A worker whose every image failed unexpectedly in `restart_after` batches in a row is taken as
    broken (a GPU left in an error state fails every call of its process, while the others' go on):
    it exits, its record saying "restart", so Ray starts it afresh and the retry runs that batch
    whole in the new process. Without this, one such worker among healthy ones failed its share of
    a job's images to the end, and the driver's error streak never saw it (the healthy workers'
    images lift in between). A fresh process that fails the batch again restarts no more: the
    cause is then not the process (a batch too large for the GPU, a bug), and retrying image by
    image would have hidden that from the streak, two batches in three failing for ever.
    """

    def __init__(
        self,
        names: list[str],
        specs: list[dict],
        output: str,
        storage_options: dict,
        max_crashes: int,
        restart_after: int = 0,
        retry_s: float | None = None,
        run_id: str = "",
        heap_keep_mib: int = 0,
    ):
        self.name = "+".join(names)
        heap.keep_freed(heap_keep_mib)  # before the model's own buffers (pipeline/heap.py)
        stages = [_start_stage(n, sp) for n, sp in zip(names, specs, strict=True)]
        self.stage = stages[0] if len(stages) == 1 else _Chain(stages)
        self.root = open_root(output, storage_options, retry_s)
        self.max_crashes = max_crashes
        self.restart_after = restart_after
        self.bad_batches = self.bad_images = 0
        self.run_id = run_id

    def __call__(self, batch: dict) -> dict:
        errs = batch.get("error")
        live = [i for i in range(len(batch["image_id"])) if errs is None or not errs[i]]
        if not live:
            return self.stage(batch)
        key = crash_record_key(self.name, self.run_id, [str(batch["image_id"][i]) for i in live])
        record = read_crash_record(self.root, key)
        if record is None or record.get("mode") == "restart":
            write_crash_record(self.root, key, {"mode": "batch"})
            out = self.stage(batch)
            if record is not None:  # the batch a broken worker left: did the fresh process help?
                self._after_restart(out, live)
            elif self._broken(out, live):
                self._restart(key, out["error"][live[0]])
        else:
            out = self._isolate(batch, live, record, key)
        self.root.remove_many([key])
        return out

    def _broken(self, out: dict, live: list[int]) -> bool:
        """Counts the batches in a row whose every live image failed unexpectedly, and their images;
        whether that reached restart_after batches and RESTART_MIN_IMAGES images (with batch_size 1,
        three images that each hit a bug would restart a healthy worker). Only whole batches count:
        in isolation a record of crashes is in play."""
        bad = _all_unexpected(out, live)
        self.bad_batches = self.bad_batches + 1 if bad else 0
        self.bad_images = self.bad_images + len(live) if bad else 0
        return 0 < self.restart_after <= self.bad_batches and self.bad_images >= RESTART_MIN_IMAGES

    def _restart(self, key: str, last: str) -> None:
        """Exit, leaving a record that has the retry run this batch whole in the fresh process."""
        write_crash_record(self.root, key, {"mode": "restart"})
        print(
            f"{self.name}: every image failed unexpectedly in {self.bad_batches} batches in a row in this worker "
            f"(pid {os.getpid()}; last: {last}); it exits so that Ray starts it afresh and retries the batch "
            "(ray.restart_worker_after)",
            file=sys.stderr,
            flush=True,
        )
        os._exit(RESTART_EXIT)

    def _after_restart(self, out: dict, live: list[int]) -> None:
        """A fresh process that fails the batch again was not the cure (a batch too large for the GPU, a
        bug): this worker restarts no more, so the error streak stops the run with the cause."""
        if _all_unexpected(out, live):
            self.restart_after = 0
            print(
                f"{self.name}: the batch failed again in a fresh worker (pid {os.getpid()}): the cause is not the "
                "process, so this worker restarts no more",
                file=sys.stderr,
                flush=True,
            )

    def _isolate(self, batch: dict, live: list[int], record: dict, key: str) -> dict:
        from operators.stages.base import object_column

        crashes: dict[str, int] = dict(record.get("crashes", {}))
        if record.get("in_flight"):
            crashes[record["in_flight"]] = crashes.get(record["in_flight"], 0) + 1
        errs = np.array([e or "" for e in batch["error"]], dtype=object)
        results: dict[int, dict] = {}
        for i in live:
            iid = str(batch["image_id"][i])
            if crashes.get(iid, 0) >= self.max_crashes:
                errs[i] = f"{self.name}: {CRASHED} {crashes[iid]} times on this image ({CAUSES})"
                continue
            write_crash_record(self.root, key, {"mode": "single", "in_flight": iid, "crashes": crashes})
            one = dict(batch)
            one["error"] = np.array([e if j == i else (e or "skipped") for j, e in enumerate(errs)], dtype=object)
            out = self.stage(one)
            results[i] = {c: out[c][i] for c in out}
        n = len(batch["image_id"])
        cols = ({c for r in results.values() for c in r} | set(getattr(self.stage, "primary", {}).values())) - {"error"}
        for c in cols:
            if c in batch:  # a column the batch had: keep rows that did not run
                values = list(batch[c])
            else:
                values = [stage_placeholder(c) for _ in range(n)]
            for i, r in results.items():
                values[i] = r[c]
            batch[c] = object_column(values)
        for i, r in results.items():
            errs[i] = r["error"]
        batch["error"] = errs
        return batch


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+>")


def clean_reason(reason: str | None) -> str | None:
    """A failure reason without what differs between two tries of the same failure: object
    addresses (`<_io.BytesIO object at 0x7f…>`), so equal failures read, and group, alike."""
    return _ADDRESS.sub(">", reason) if reason else reason


_SPECIFICS = [
    # quoted names, ids, values; not a quoted token without a letter or digit, which is the reason's own
    # word: "escapes the image root (absolute or '..')" read "(absolute or '…')" (QA)
    (re.compile(r"'[^']*'|\"[^\"]*\""), lambda m: "'…'" if re.search(r"[^\W_]", m[0]) else m[0]),
    (re.compile(r"(?:\b[A-Za-z][\w+.-]*://|(?<!\w)[/~])\S*|\S+/\S+\.\w+"), "…"),  # URLs, paths, files
    (re.compile(r"\b\d+x\d+\b"), "NxN"),  # sizes
    (
        re.compile(r"\b0x[0-9a-fA-F]+\b|(?:(?<![\w)\]])-)?\b\d+(\.\d+)?(e[-+]?\d+)?\b"),
        "N",
    ),  # numbers (signed), addresses
]


def reason_kind(reason: str) -> str:
    """A failure reason with what is specific to one image (paths, quoted names, numbers) replaced,
    so `fetch: missing file /data/a.jpg` and `... /data/b.jpg` count as one kind. Control characters are
    written out first (\\n, \\xNN): a newline in a file name split its path in two kinds (QA)."""
    reason = shown(reason)
    for pattern, repl in _SPECIFICS:
        reason = pattern.sub(repl, reason)
    return reason


def reason_kinds(reasons) -> dict[str, dict]:
    """{kind: {"n": count, "example": one reason, "same": all reasons identical}} over failure
    reasons, most common first."""
    kinds: dict[str, dict] = {}
    _count_kinds(kinds, reasons)
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]["n"]))


def _count_kinds(kinds: dict[str, dict], reasons) -> None:
    """Add reasons to reason_kinds' table `kinds`, in place."""
    for r in map(str, reasons):
        k = kinds.setdefault(reason_kind(r), {"n": 0, "example": r, "same": True})
        k["n"] += 1
        k["same"] &= k["example"] == r  # every reason of the kind word for word: show it whole


def merged_skipped(per_run: list) -> dict | None:
    """RunSummary.skipped_counts of several runs (None for a run without) as one: annotations and scenes
    summed, kinds merged (an example word for word when every run's was the same), at most 10."""
    total, scenes, kinds = 0, 0, {}
    for one in per_run:
        if not isinstance(one, dict) or not isinstance(one.get("annotations"), int):
            continue
        total += one["annotations"]
        scenes += int(one.get("scenes") or 0)
        for kind, k in (one.get("kinds") or {}).items():
            if not isinstance(k, dict) or not isinstance(k.get("n"), int):
                continue
            had = kinds.setdefault(kind, {"n": 0, "example": k.get("example"), "same": True})
            had["n"] += k["n"]
            had["same"] = had["same"] and bool(k.get("same")) and had["example"] == k.get("example")
    if not total:
        return None
    top = sorted(kinds.items(), key=lambda kv: -kv[1]["n"])[:10]
    return {"annotations": total, "scenes": scenes, "kinds": dict(top)}


def clear_stale_crash_records(root, before: float) -> int:
    """Remove the crash records written before `before` (a run's start); returns how many.

    Called when a run has finished every batch: a record of its own is removed by its batch, so any
    older one is left by an earlier job stopped with that batch in flight, whose images have been
    batched afresh since. Records of a start that began later (another driver) are kept.
    """
    stale = []
    for rel in root.list(CRASH_DIR):
        try:
            t = json.loads(root.read_bytes(rel)).get("t")
        except FileNotFoundError:
            continue
        except ValueError:  # a torn or foreign file: not a record this version writes
            t = None
        if not isinstance(t, int | float) or t < before:
            stale.append(rel)
    root.remove_many(stale)
    if root.is_local:  # each batch's record comes and goes: a finished root keeps no empty folder
        with contextlib.suppress(OSError):
            os.rmdir(root.path(CRASH_DIR))
    return len(stale)


class _Chain:
    """Several model stages in one actor (`actor_group`): their weights share one process and
    the batch goes from one model to the next without an object-store hop."""

    def __init__(self, stages: list):
        self.stages = stages
        self.primary = {c: c for st in stages for c in getattr(st, "primary", {}).values()}

    def __call__(self, batch: dict) -> dict:
        for st in self.stages:
            batch = st(batch)
        return batch


WRITE_BEHIND_MAX_BYTES = 64 << 20
"""A scene of up to this many bytes of arrays (about 2 MP of image) is written while the next image is
lifted; a larger one before, so a write task never holds two large scenes (16 MP: ~560 MB each)."""


def _scene_nbytes(scene: dict) -> int:
    return sum(v.nbytes for v in scene.values() if isinstance(v, np.ndarray))


def _commit_key(ids: list[str], attempts: dict) -> str:
    return batch_key(ids, attempt=max(int(attempts.get(i, 0)) + 1 for i in ids))


def _lift_committed(
    batch: dict,
    output: str,
    storage_options: dict,
    attempts: dict,
    run_id: str = "",
    retry_s: float | None = None,
    **_lift: object,
) -> dict | None:
    """_lift_write's result for a batch committed already, or None. By this run (Ray re-ran a task
    whose worker died after the marker), or by another run on this root: the first commit stands, so
    it is reported rather than scenes and the index part it lists rewritten; the marker's writer
    tells whose it was."""
    root = open_root(output, storage_options, retry_s)
    return _committed_in(CommitLog(root), [str(x) for x in batch["image_id"]], attempts, run_id)


def _committed_in(log: CommitLog, ids: list[str], attempts: dict, run_id: str) -> dict | None:
    marker = log.marker_path(_commit_key(ids, attempts))
    if not log.root.exists(marker):
        return None
    return _committed_result(log, marker, ids, elsewhere=_elsewhere(log, marker, run_id))


def _lift_write(
    batch: dict,
    output: str,
    storage_options: dict,
    lift_kwargs: dict,
    attempts: dict,
    config_hash: str = "",
    run_id: str = "",
    retry_s: float | None = None,
) -> dict:
    """Lift every row, write its scene, then its index part, then the commit marker (last).

    Each scene's camera.json and index row name the config hash it was made with, so a root
    continued with --force-config tells its scenes apart."""
    from operators.geometry.lift import FilterConfig
    from operators.stages.lift import LiftStage

    root = open_root(output, storage_options, retry_s)
    ids = [str(x) for x in batch["image_id"]]
    log = CommitLog(root)
    done = _committed_in(log, ids, attempts, run_id)
    if done is not None:
        return done
    key = _commit_key(ids, attempts)
    marker = log.marker_path(key)
    kwargs = dict(lift_kwargs)
    kwargs["filters"] = FilterConfig(**kwargs.pop("filters"))
    stage = LiftStage(**kwargs)
    records, index_rows = [], []
    skipped: dict[str, str] = {}  # image id -> the reasons of its annotations not lifted, one a line

    def record(i: int, att: int, err: str) -> None:
        status = "failed" if err else "ok"
        records.append({"image_id": ids[i], "status": status, "reason": clean_reason(err) or None, "attempts": att})

    def settle(i: int, att: int, written: Future) -> None:
        try:
            index_rows.append(written.result())
        except (ValueError, OSError) as e:
            if transient_store_error(e):  # the store stayed away past ray.storage_retry_s: the run ends
                raise
            if _out_of_space(e):
                raise OutputFull.of(e, root, f"the scene of {ids[i]!r}") from e
            record(i, att, unexpected_reason("write", e))
            return
        record(i, att, "")

    # Each scene is written (its files fsync'd: ~10 ms of waiting for a 640×480 scene on a local disk,
    # round trips on an object store) in a background thread while the next image is lifted; at most
    # one write is in flight, and a scene above WRITE_BEHIND_MAX_BYTES is written before the next lift.
    with ThreadPoolExecutor(1, thread_name_prefix="lift3d-write") as writer:
        pending: tuple | None = None  # (row index, attempt, Future) of the scene being written
        for i, scene, err in stage.scenes(batch):
            att = int(attempts.get(ids[i], 0)) + 1
            if pending is not None:
                settle(*pending)
                pending = None
            if scene is None:
                record(i, att, err)
                continue
            left_out = scene["camera"].get("skipped_annotations", ())
            skipped[ids[i]] = "\n".join(" ".join(str(a["reason"]).split()) for a in left_out)
            if config_hash:
                scene["camera"]["config_hash"] = config_hash
                scene["camera"]["outputs_rev"] = OUTPUTS_REV
                scene["summary"]["config_hash"] = config_hash
            pending = (i, att, writer.submit(write_scene, root, scene))
            if _scene_nbytes(scene) > WRITE_BEHIND_MAX_BYTES:
                settle(*pending)
                pending = None
            del scene  # the writer holds it until written
        if pending is not None:
            settle(*pending)
    # Another driver on this root (the same config, so the same batches) may have committed the batch
    # while this task lifted it: its commit stands, and this task writes nothing more. (Should its
    # marker land after this look, the part written below is this run's own, beside the other's:
    # index parts carry their run's tag, and read_index keeps the rows of images lifted ok.)
    done = _committed_in(log, ids, attempts, run_id)
    if done is not None:
        return done
    tag = writer_tag(run_id)
    try:
        if index_rows:
            write_index_part(root, index_rows, key, tag)
        else:
            # Every image failed. An attempt of this run at this same batch killed before its marker may
            # have left a part (its rows would count for nothing: read_index keeps lifted images' rows).
            root.remove_many([index_part_path(key, tag)])
        committed = log.commit(key, records, writer=run_id or None)
    except OSError as e:
        if _out_of_space(e):
            raise OutputFull.of(e, root, "the index part and commit marker of a batch") from e
        raise
    if not committed:
        # Its commit stands; these images count as done elsewhere, not as lifted by this run (unless
        # the winner is this run's own retry of the task, which the marker's writer tells).
        mine = bool(run_id) and log.writer_of(marker) == run_id
        return _committed_result(log, marker, ids, elsewhere=not mine)
    return {
        "image_id": np.array(ids, dtype=object),
        "status": np.array([r["status"] for r in records], dtype=object),
        "reason": np.array([r["reason"] or "" for r in records], dtype=object),
        "elsewhere": np.zeros(len(ids), dtype=bool),
        "skipped": np.array([skipped.get(r["image_id"], "") * (r["status"] == "ok") for r in records], dtype=object),
        "marker": np.full(len(ids), marker, dtype=object),
    }


NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def _out_of_space(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in NO_SPACE_ERRNOS


class OutputFull(OSError):
    """The output root has no space left (ENOSPC, EDQUOT) while a write task wrote its batch.

    Not the images' fault: the task raises instead of recording them as failed, so it writes no
    marker, the run stops (Ray Data ends the execution at a task's exception) and a plain rerun lifts
    the batch once space is freed. Recorded as failed, every image of the run's remaining batches
    failed within seconds (the error streak stops a run only after 1000 of them, a 30-image run
    exited 0), and a rerun skipped them all unless told --retry-failed (QA)."""

    @classmethod
    def of(cls, e: OSError, root, what: str) -> OutputFull:
        why = e.strerror or os.strerror(e.errno)
        return cls(e.errno, f"{why}: the output root {root} is full (writing {what})")


def _elsewhere(log: CommitLog, marker: str, run_id: str) -> bool:
    """Whether a marker was written by a run other than `run_id` (unknown writer: taken as ours)."""
    writer = log.writer_of(marker)
    return bool(run_id and writer and writer != run_id)


def _committed_result(log: CommitLog, marker: str, ids: list[str], elsewhere: bool) -> dict:
    """A write task's result read from its batch's existing marker."""
    done = log.read_table(paths=[marker]).to_pydict()
    by_id = dict(zip(done["image_id"], zip(done["status"], done["reason"], strict=True), strict=True))
    return {
        "image_id": np.array(ids, dtype=object),
        "status": np.array([by_id[i][0] for i in ids], dtype=object),
        "reason": np.array([by_id[i][1] or "" for i in ids], dtype=object),
        "elsewhere": np.full(len(ids), elsewhere, dtype=bool),
        "skipped": np.full(len(ids), "", dtype=object),  # counted by the run that lifted them
        "marker": np.full(len(ids), marker, dtype=object),
    }


# ------------------------------------------------------------------ driver
def _stage_spec(stage) -> dict:
    return stage.model_dump(mode="json")


@dataclass
class InputPlan:
    """What a run must do. Small sources come as one table; an index comes as its shard files,
    read by the workers (the driver only reads their image_id columns)."""

    table: pa.Table | None
    shards: list[str]
    n_todo: int
    summary: RunSummary
    attempts: dict
    categories: list
    skip: set = field(default_factory=set)
    forced: bool = False  # --force-config continues a root started with another config
    cfg: RunConfig | None = None  # the config the rows were made with: every local path absolute
    notes: list[str] = field(default_factory=list)  # the source's (SourceRows.notes), for the run to warn of
    markers: frozenset[str] = frozenset()  # the commit markers the plan read (a stop counts those written after)


def plan_input(cfg: RunConfig, retry_failed: bool, force_config: bool) -> InputPlan:
    """Resolve what this run must do: the rows still to lift, and the run.json checks.

    run.json is created only once the source has loaded and the plan stands, so a start that fails
    on a wrong source (a typo in a path) does not tie the output root to that broken config.

    Local paths are made absolute first (with_absolute_paths), in the rows and in run.json: Ray
    workers resolve a relative path against their own working directory, which on a cluster started
    elsewhere (`--address`) is not the driver's (every image was a missing file, and the outputs
    were split between two folders). Roots hashed before that rule are matched with the config as
    written.
    """
    spelled, cfg = cfg, with_absolute_paths(cfg)
    root = open_root(cfg.output, cfg.storage_options)  # no retries: a mistyped endpoint fails the start at once
    h = config_hash(spelled)
    existing = read_run_json(root)
    if existing is None:
        _check_new_root(root, cfg.output)
    if existing is not None and scrub_run_json(root, existing, without_secrets):
        existing = read_run_json(root)  # a root from before credentials were kept out: now they are
    log = CommitLog(root)
    state = log.load()
    taken_over = ""
    if existing is not None and not _hash_matches(spelled, existing, h) and _abandoned(root, state, existing):
        # No image was ever lifted under that config and every run of it has ended (its start
        # failed, say on a model that would not load, or it failed every image: a column typo):
        # nothing would mix, so this config takes the root over instead of being refused. The
        # failures recorded are that config's: they go too (QA: kept, a forced run then lifted every
        # image and the root still named the config that made none, refusing the one that made all).
        if state.failed:
            taken_over = (
                f"note: {cfg.output}: its config (hash {existing.get('config_hash')}) lifted no image and recorded "
                f"{len(state.failed)} failure(s); this config takes the root over and those records are cleared"
            )
        root.remove_many([RUN_JSON, CATEGORIES_FILE, *log.marker_files()])
        _supersede_runs(root)
        existing = None
        state = log.load()
    cfg = _with_dataset(spelled, cfg, existing, h, force_config)
    kept_name = ""
    named, own = getattr(cfg.source, "dataset", None), default_dataset(spelled.source)
    if force_config and getattr(spelled.source, "dataset", None) is None and named != own:  # the root's (_dataset_name)
        kept_name = (
            f"note: image ids keep this root's dataset name {named!r} (its first run's), not {own!r}; "
            "set source.dataset to name them otherwise"
        )
    if existing is not None and not force_config:
        _check_hash(spelled, existing, h, cfg)
    if isinstance(cfg.source, IndexSource):
        plan = _plan_index(cfg, state, retry_failed, h)
    else:
        plan = _plan_table(cfg, state, retry_failed, h)
    if existing is None or not force_config:
        # Another start may have created run.json meanwhile; the first one wins, so check again.
        doc = cfg.model_dump(mode="json")
        doc["storage_options"] = without_secrets(doc["storage_options"])  # never into the dataset
        try:
            created = write_run_json(root, doc, h, versions())
        except OSError as e:  # QA: a bare "FileNotFoundError: ... '/proc/nope'" named no field
            if not root.is_local or e.errno is None:
                raise
            raise OSError(e.errno, f"output {cfg.output}: cannot write the output root there ({e.strerror})") from None
        if not force_config:
            _check_hash(spelled, created, h, cfg)
    _check_categories_file(root, plan.categories, force_config)
    plan.forced = force_config and existing is not None and not _hash_matches(spelled, existing, h)
    plan.cfg = cfg
    plan.markers = state.markers
    plan.notes = [*filter(None, [taken_over, kept_name]), *plan.notes]
    return plan


def _check_new_root(root, output: str) -> None:
    """Refuse a local output folder that holds files of its own and no run.json: the run wrote its
    scenes, _commits/ and run.json among them without a word (QA: `output: .`, `output: ~`), and no
    later command could tell them apart. Hidden files (.DS_Store, .gitkeep) and a root's own entries
    (a takeover, a run whose run.json was lost) are fine. An S3 prefix alike, from one page of its
    listing (Root.top_names: a prefix of a bucket holding a user's objects got scenes/ and _commits/
    among them); other object stores offer no bounded listing and are left alone. A `lift3d index` is
    refused by name, and a root inside another root too."""
    if root.exists("index.json"):  # coco_index's; a run root has index/ parts instead
        raise ConfigError(
            f"output {output} holds a `lift3d index` (index.json, its categories.json and shards): "
            "a run there would mix its files with the index's; pick another output root"
        )
    outer = _enclosing_root(root)
    if outer is not None:
        raise ConfigError(
            f"output {output} lies inside the output root {outer} (it has a run.json): the run would put its "
            "files among that root's; give a root outside it"
        )
    names = root.top_names()
    if names is None:
        return
    # what a lift3d output root holds at its top: a folder of only these (and hidden files) may become one
    own = {RUN_JSON, CATEGORIES_FILE, RUNS_DIR, COMMITS_DIR, CRASH_DIR, INDEX_DIR, SCENES_DIR, SPLITS_DIR}
    foreign = sorted(n for n in names if not n.startswith(".") and n not in own)
    if foreign:
        raise ConfigError(
            f"output {output} is a {'folder' if root.is_local else 'prefix'} with files of its own "
            f"({some_names(foreign)}) and no lift3d run (no run.json): the run would write its scenes among "
            f"them; give a new or empty {'folder' if root.is_local else 'prefix'}"
        )


def _enclosing_root(root) -> str | None:
    """The nearest folder (or prefix) above root that is a lift3d output root (holds lift3d's run.json:
    a JSON object with a config_hash), or None: a root made in another's scenes/ was accepted, and its
    files lay among that root's scenes. Another tool's run.json above is no root."""
    parts = root.fs_root.rstrip("/").split("/")
    for k in range(len(parts) - 1, 0, -1):
        above = "/".join(parts[:k])
        if not above.strip("/"):
            return None
        url = above if root.is_local else f"{root.url.partition('://')[0]}://{above}"
        try:
            if read_run_json(Root(fs=root.fs, fs_root=above, url=url)) is not None:
                return url
        except Exception:  # noqa: BLE001 — another tool's run.json, unreadable, a prefix these credentials may not read
            continue
    return None


def _dataset_name(spelled: RunConfig, run_json: dict | None, h: str, forced: bool = False) -> str | None:
    """The dataset name of the image ids of a source whose `dataset` is not set: the one the root's
    run.json recorded at its first run, when this config continues it (forced: --force-config, a
    source of the same type); else that of the path as written (a folder `.` names its ids `data/...`).

    The root's name wins because the path as written differs between the ways one config reaches a
    root: `lift3d submit` sends the cluster the paths absolute (the folder `.` becomes the working
    folder's name), and both hash alike. Without it a root started by `run` and continued by
    `submit`, or the other way, lifted every image a second time under new ids. A forced run over a
    renamed manifest (`frames_fixed.jsonl`) named its images anew and lifted them all again (QA)."""
    recorded = ((run_json or {}).get("config") or {}).get("source") or {}
    same_type = recorded.get("type") == spelled.source.type
    if run_json is not None and (_hash_matches(spelled, run_json, h) or (forced and same_type)):
        name = recorded.get("dataset")
        if isinstance(name, str) and name:
            return name
    return default_dataset(spelled.source)


def _with_dataset(spelled: RunConfig, cfg: RunConfig, run_json: dict | None, h: str, forced: bool = False) -> RunConfig:
    """cfg (spelled's paths made absolute) with its source's dataset named (_dataset_name), as run.json holds it."""
    if getattr(cfg.source, "dataset", "") is not None:
        return cfg
    return cfg.model_copy(
        update={"source": cfg.source.model_copy(update={"dataset": _dataset_name(spelled, run_json, h, forced)})}
    )


def config_mismatch(cfg: RunConfig, run_json: dict) -> str | None:
    """None when `lift3d run` of `cfg` continues the root whose run.json this is; else why it would
    refuse (the hashes and what differs). For `lift3d status CONFIG`, which reads the root of a
    config that may have been edited since the root was written."""
    h = config_hash(cfg)
    try:
        _check_hash(cfg, run_json, h, _with_dataset(cfg, with_absolute_paths(cfg), run_json, h))
    except ConfigError as e:
        return str(e)
    return None


def local_root_problem(cfg: RunConfig) -> str | None:
    """Why `lift3d run` of cfg would refuse its output root, read without writing: another config's root,
    a `lift3d index`, a folder with files of its own, one inside another root. None when it would go on,
    and for an object-store root (`lift3d validate` reaches no store)."""
    if "://" in cfg.output:  # no store is reached: only what the URL itself says (QA: s3:// passed)
        problem = root_url_problem(normal_url(cfg.output))
        return None if problem is None else f"output {cfg.output!r}: {problem}"
    try:
        root = open_root(with_absolute_paths(cfg).output, cfg.storage_options)
        run_json = read_run_json(root)
        if run_json is not None:  # a root no run of its config committed to is taken over (plan_input)
            mismatch = config_mismatch(cfg, run_json)
            return mismatch if mismatch and not _abandoned(root, CommitLog(root).load(), run_json) else None
        _check_new_root(root, cfg.output)
    except (ConfigError, ValueError, OSError) as e:
        return str(e)
    return None


def _check_categories_file(root, categories: list, force_config: bool) -> None:
    """Store the run's category table in the root (segment k = categories[k]), and refuse to go on
    with another one: the config hash names the source's files, not what they hold, so an edited
    categories file would give the same segment numbers to other categories."""
    change = category_change(root, categories, write_categories(root, categories, replace=force_config))
    if change:
        raise ConfigError(f"{change}. Use a new output root, or pass --force-config to continue with the new table.")


def category_change(root, categories: list, there: list[dict] | None) -> str | None:
    """Why the category table `there` (the root's categories.json) is not the source's `categories`
    now, or None when it is (or the root has none)."""
    if there is None:
        return None
    now = [(c["id"], c["name"]) for c in category_table(categories)]
    old = [(c.get("id"), c.get("name")) for c in there]
    if old == now:
        return None
    k = next((k for k, (a, b) in enumerate(zip(old, now, strict=False)) if a != b), None)
    if k is None:
        diff = f"{len(old)} categories there, {len(now)} now"
    else:
        diff = f"segment {k} is {old[k][0]}:{old[k][1]!r} there, {now[k][0]}:{now[k][1]!r} now"
    return (
        f"{root.path(CATEGORIES_FILE)}: the source's category table changed since this root started ({diff}), "
        "so segment numbers would mean other categories in new scenes"
    )


def _abandoned(root, state, run_json: dict) -> bool:
    """Whether a root holds no lifted image (its markers, if any, record failures only), and the
    config its run.json names has run and no run is live: then no scene of that config exists and no
    driver is still starting with it. A start
    that wrote run.json but has not journaled yet keeps its claim (its hash has no entry). A run
    killed outright (SIGKILL, the OOM killer, a lost node) journals no end: it is over once its
    process is gone (this host) or its heartbeat is stale (other_live_runs); before, such a root
    refused every other config for good."""
    if state.done:
        return False
    runs = read_journal(root)
    mine = [r for r in runs if r.get("config_hash") == run_json.get("config_hash")]
    return bool(mine) and not other_live_runs(runs, {})


def _supersede_runs(root) -> None:
    """Mark every journaled run of a root taken over (_abandoned) as superseded: none committed
    anything, so `lift3d status` lists no second config for them."""
    for rel in root.list(RUNS_DIR):
        try:
            doc = json.loads(root.read_bytes(rel))
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and not doc.get("superseded"):
            root.write_bytes_atomic(rel, json.dumps({**doc, "superseded": True}, indent=1).encode())


def _hash_matches(cfg: RunConfig, run_json: dict, h: str) -> bool:
    stored = run_json.get("config_hash")
    # A root started before local source (or model) paths were hashed absolute carries the hash of
    # the paths as they were spelled then; that spelling still continues it.
    return stored in (
        h,
        config_hash(cfg, options_as_spelled=True),
        config_hash(cfg, models_as_spelled=True),
        config_hash(cfg, paths_as_spelled=True),
    )


def _check_hash(cfg: RunConfig, run_json: dict, h: str, written: RunConfig | None = None) -> None:
    if _hash_matches(cfg, run_json, h):
        return
    missing = [
        f"source.{key} {getattr(cfg.source, key)!r} does not exist"
        for key in SOURCE_PATH_FIELDS
        if isinstance(getattr(cfg.source, key, None), str)
        and "://" not in getattr(cfg.source, key)
        and not os.path.exists(os.path.expanduser(getattr(cfg.source, key)))
    ]
    hint = f" (note: {'; '.join(missing)} — a typo?)" if missing else ""
    # written: this config as run.json would hold it (paths absolute, dataset named), so that only
    # real differences show
    changed = config_differences(run_json.get("config") or {}, (written or cfg).model_dump(mode="json"))
    what = ("\n  what differs from the root's run.json:\n    " + "\n    ".join(changed) + "\n") if changed else " "
    raise ConfigError(
        f"{cfg.output} was written with config hash {run_json.get('config_hash')} but this config "
        f"hashes to {h}: the outputs would mix two configs{hint}.{what}Use a new output root, or pass "
        "--force-config to continue anyway."
    )


def _annotated_rows(annotations: pa.ChunkedArray | pa.Array) -> int:
    """How many `annotations` cells hold at least one annotation (not null, "" or an empty list)."""
    bare = pc.replace_substring_regex(pc.fill_null(annotations, ""), pattern=r"\s+", replacement="")
    return int(pc.sum(pc.invert(pc.is_in(bare, value_set=pa.array(["", "[]"], pa.string())))).as_py() or 0)


def _check_category_table(cfg: RunConfig, count_annotated: Callable[[], int], what: str, categories: list) -> None:
    """Refuse a source whose rows carry annotations but which has no category table: the lift would
    label every point with segment -1 (no category) without saying so. The annotations are counted
    only when the table is missing (the count reads every annotation's text, or the index's json)."""
    if categories:
        return
    n_annotated = count_annotated()
    if n_annotated == 0:
        return
    src = cfg.source
    if isinstance(src, ManifestSource):
        how = (
            "set `source.categories` to a JSON file of the COCO categories the annotations' "
            'category_id refer to ([{id, name}, ...] or {"categories": [...]})'
        )
    elif isinstance(src, CocoSource):
        how = f"add the `categories` list ([{{id, name}}, ...]) to {src.annotations}"
    elif isinstance(src, IndexSource):
        how = f"rebuild the index (`lift3d index`) from a COCO JSON whose `categories` list is not empty ({src.path})"
    else:
        how = "give the source a category table"
    raise SourceError(
        f"source: {n_annotated} {what} but the source has no category table, so every point of "
        f"those images would get segment -1; {how}"
    )


def _n_failed_before(ids, state) -> int:
    """How many of the source's ids the commit log records as failed (skipped without --retry-failed)."""
    if not state.failed:
        return 0
    failed = pa.array(list(state.failed), pa.string())
    return int(pc.sum(pc.is_in(ids, value_set=failed)).as_py() or 0)


def _check_whole_source(cfg: RunConfig, table: pa.Table, notes: list[str] = ()) -> None:
    """Refuse a source that cannot give a single image, instead of failing every row one by one
    (a COCO image folder that does not exist gave 300 × "missing file" and exit code 0)."""
    src = cfg.source
    if isinstance(src, FolderSource) and table.num_rows == 0:
        if notes:  # its files were left out (output roots inside it): that, not the extensions, is why
            why = "".join(f"\n  {n.removeprefix('note: ')}" for n in notes)
            raise SourceError(f"source.path {src.path!r}: no images left to lift{why}")
        raise SourceError(
            f"source.path {src.path!r}: no images found (files ending {', '.join(name_endings(src.extensions))}); "
            "set source.extensions for other file types"
        )
    if isinstance(src, ManifestSource):
        if table.num_rows == 0:
            raise SourceError(f"source.path {src.path!r}: the manifest has no rows")  # as an empty folder
        no_image = pc.sum(pc.equal(pc.fill_null(table["error"], ""), "source: row has no `image`")).as_py()
        if no_image == table.num_rows:
            raise SourceError(
                f"source.path {src.path!r}: none of its {table.num_rows} rows has an `image` (the path or URL of "
                "the picture); a ground-truth file for `lift3d eval --gt` is another format"
            )
        check_read_columns(cfg, table, f"source.path {src.path!r}")
        _check_first_images(f"source.path {src.path!r}: its rows' images", table, cfg.storage_options)
    if isinstance(src, CocoSource):
        if table.num_rows == 0:  # as an empty folder or manifest (it ran, lifting nothing, with exit 0)
            why = "".join(f"\n  {n.removeprefix('note: ')}" for n in notes)  # which entries, and why not
            raise SourceError(f"source.annotations {src.annotations!r}: the COCO JSON lists no usable `images`{why}")
        check_images_root("source.images", src.images, cfg.storage_options)
        _check_first_images(f"source.images {src.images!r}", table, cfg.storage_options)


def _check_first_images(where: str, table: pa.Table, storage_options: dict | None) -> None:
    """Refuse a source whose first images on an object store (or the web) are none of them there: a typo
    in the bucket or prefix recorded every image as "fetch: missing file", one by one, and the run went
    through all of them (the image's own fault counts toward no error streak; QA). A store that refuses
    the credentials ends the start with its one line (the command's storage_error)."""
    probed, missing = probe_images(table, storage_options, PROBED_IMAGES)
    # A few dead links among local files are those rows' own failures: one such URL before three local
    # images refused the whole job (QA). The sample speaks for the source when it is full, or when the
    # source holds no local image.
    if probed and len(missing) == len(probed) and (len(probed) >= PROBED_IMAGES or not _has_local_image(table)):
        shown = ", ".join(missing[:2]) + (", ..." if len(missing) > 2 else "")
        raise SourceError(
            f"{where}: none of the first {len(probed)} is there ({shown}): a wrong bucket or prefix? "
            "Nothing was written"
        )


PROBED_IMAGES = 5
"""How many of a source's first object-store or web images _check_first_images looks up."""


def _has_local_image(table: pa.Table) -> bool:
    """Whether a row without an error of its own names a local image (a path, or a file:// URL)."""
    uri = pc.fill_null(table["uri"], "")
    local = pc.and_(
        pc.not_equal(uri, ""),
        pc.or_(pc.invert(pc.match_substring(uri, "://")), pc.starts_with(uri, "file://")),
    )
    ok = pc.equal(pc.fill_null(table["error"], ""), "")
    return bool(pc.any(pc.and_(local, ok)).as_py())


def check_manifest_rows(cfg: RunConfig) -> list[str]:
    """The checks a run makes of a manifest source's rows before anything starts (_check_whole_source):
    for `lift3d validate`, which reads the manifest but no image. Returns the notes a run would print."""
    src = load_source(cfg.source, cfg.storage_options, cfg.output, file_columns(cfg))
    _check_whole_source(with_absolute_paths(cfg), src.table, src.notes)
    return src.notes


def check_read_columns(cfg: RunConfig, table: pa.Table, where: str) -> None:
    """Refuse a stage whose column no manifest row has (a typo, `column: KK`): every image failed with
    "source row has no 'KK' value", and the root then needed --force-config --retry-failed (QA). A
    column some rows have is the data's business: the others fail one by one. where: the rows' file,
    as the message names it. `lift3d eval` checks its ground-truth rows the same way."""
    meta = pc.fill_null(table["meta"], "{}")
    for name, _, column in read_columns(cfg):
        key = json.dumps(column) + ": "  # how json.dumps writes the rows' meta keys (sources._table)
        candidates = meta.filter(pc.match_substring(meta, key))  # the text may also be a nested key's
        if any(column in json.loads(text) for text in _first_rows(candidates)):
            continue
        have: set[str] = set()
        for text in meta.slice(0, 200).to_pylist():
            have.update(k for k in json.loads(text or "{}") if k != EXACT_URI)
        close = difflib.get_close_matches(column, sorted(have), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise SourceError(
            f"stages.{name}.column {column!r}: none of the {table.num_rows} rows of {where} has it (their "
            f"columns: {', '.join(sorted(have | {'image'}))}){hint}"
        )
    _check_relative_kind(cfg, meta, where)


def _check_relative_kind(cfg: RunConfig, meta: pa.ChunkedArray, where: str) -> None:
    """Refuse an `input` relative-depth stage whose maps' kind nothing gives: no `kind:`, and no row has a
    `<column>_kind` (or `depth_rel_kind`) value. Every image failed with "relative depth kind unknown
    (None)", as the image's own fault, so ray.max_error_streak never stopped the run (QA)."""
    stage = cfg.stages.relative_depth
    if stage is None or stage.backend != "input" or stage.kind:
        return
    column = stage.column or "depth"
    for key in (f"{column}_kind", "depth_rel_kind"):
        candidates = meta.filter(pc.match_substring(meta, json.dumps(key) + ": "))
        if any(key in json.loads(text) for text in _first_rows(candidates)):
            return
    raise SourceError(
        f"stages.relative_depth: nothing gives the kind of the relative maps in column {column!r} (none of the "
        f"{len(meta)} rows of {where} has a {column + '_kind'!r} value): set stages.relative_depth.kind to one "
        "of scale_invariant_depth, affine_invariant_depth, affine_invariant_disparity"
    )


def _first_rows(texts: pa.ChunkedArray | pa.Array, batch: int = 256):
    """The values of texts, a slice at a time (a column that is there is found in the first)."""
    for start in range(0, len(texts), batch):
        yield from texts.slice(start, batch).to_pylist()


def check_images_root(field_name: str, images: str, storage_options: dict | None) -> None:
    """A local image root must be a folder. URLs are left to the rows: an HTTP server need not
    list folders, and an object-store prefix is no folder until it holds objects."""
    if "://" in images and not images.startswith("file://"):
        return
    if not os.path.isdir(os.path.expanduser(images.removeprefix("file://"))):
        raise SourceError(f"{field_name} {images!r} is not a folder: the images' file_name entries are relative to it")


def _plan_table(cfg: RunConfig, state, retry_failed: bool, h: str) -> InputPlan:
    src = load_source(cfg.source, cfg.storage_options, cfg.output, file_columns(cfg))
    table = src.table
    _check_whole_source(cfg, table, src.notes)
    _check_category_table(
        cfg, lambda: _annotated_rows(table["annotations"]), "row(s) carry annotations", src.categories
    )
    summary = RunSummary(output=cfg.output, config_hash=h, total=table.num_rows)
    skip = state.ids_to_skip(retry_failed)
    if skip:
        keep = pc.invert(pc.is_in(table["image_id"], value_set=pa.array(list(skip), pa.string())))
        table = table.filter(keep)
    summary.skipped_done = summary.total - table.num_rows
    if not retry_failed:
        summary.skipped_failed = _n_failed_before(src.table["image_id"], state)
    if cfg.limit is not None:
        summary.left_by_limit = max(table.num_rows - cfg.limit, 0)
        table = table.slice(0, cfg.limit)
    attempts = {}
    if retry_failed and state.failed:
        pending = set(table["image_id"].to_pylist())
        attempts = {k: v for k, v in state.attempts.items() if k in pending}
    return InputPlan(table, [], table.num_rows, summary, attempts, src.categories, notes=src.notes)


def _plan_index(cfg: RunConfig, state, retry_failed: bool, h: str) -> InputPlan:
    from pipeline.coco_index import index_notes, list_shards
    from pipeline.coco_index import read_index as read_coco_index

    so = cfg.storage_options
    shards = list_shards(cfg.source.path, so)
    ids = _shard_ids(shards, so)
    skip = state.ids_to_skip(retry_failed)
    n_skip = int(pc.sum(pc.is_in(ids, value_set=pa.array(list(skip), pa.string()))).as_py() or 0) if skip else 0
    todo = len(ids) - n_skip if cfg.limit is None else min(len(ids) - n_skip, cfg.limit)
    summary = RunSummary(output=cfg.output, config_hash=h, total=len(ids), skipped_done=n_skip)
    summary.left_by_limit = len(ids) - n_skip - todo
    if not retry_failed:
        summary.skipped_failed = _n_failed_before(ids, state)
    attempts = {k: v for k, v in state.attempts.items() if k in state.failed} if retry_failed else {}
    root = open_root(cfg.source.path, so)
    categories = check_categories(json.loads(root.read_bytes("categories.json")), f"{cfg.source.path}/categories.json")
    index = read_coco_index(cfg.source.path, so)
    images_root = index.get("images_root")
    if images_root:
        check_images_root(f"the index's images_root ({cfg.source.path}/index.json)", images_root, so)
    notes = index_notes(index, f"source.path ({cfg.source.path}), from its COCO JSON")

    def n_annotated() -> int:  # index.json counts each shard's annotations (attached ones; orphans are not)
        return sum(int(s.get("annotations") or 0) for s in read_coco_index(cfg.source.path, so)["shards"])

    _check_category_table(cfg, n_annotated, "annotation(s) are attached to its images", categories)
    return InputPlan(None, shards, todo, summary, attempts, categories, skip, notes=notes)


def _read_parquet(path: str, storage_options: dict | None, columns: list[str] | None = None) -> pa.Table:
    import pyarrow.parquet as pq

    with open_url(path, storage_options) as f:
        return pq.read_table(f, columns=columns)


def _shard_ids(shards: list[str], storage_options: dict | None) -> pa.Array:
    """The image ids of an index's shards, in order: their image_id column alone."""
    cols = [_read_parquet(p, storage_options, columns=["image_id"])["image_id"].combine_chunks() for p in shards]
    return pa.concat_arrays(cols) if cols else pa.array([], pa.string())


def _drop_ids(batch: pa.Table, skip) -> pa.Table:
    """Remove already committed rows (skip: an ObjectRef of a pyarrow string array)."""
    import ray

    skip = ray.get(skip) if isinstance(skip, ray.ObjectRef) else skip
    return batch.filter(pc.invert(pc.is_in(batch["image_id"], value_set=skip)))


def _read_shards(batch: dict, storage_options: dict) -> pa.Table:
    """One shard path per row → that shard's rows (a task per shard, streamed)."""
    return pa.concat_tables([_read_parquet(str(p), storage_options) for p in batch["path"]])


def missing_backend_packages(cfg: RunConfig) -> list[str]:
    """The model stages whose packages this Python lacks (backends.base.missing_packages), one line
    each. Stages with a runtime_env are left out: their workers install their own."""
    from operators.backends.base import missing_packages

    out = []
    for name, stage in _local_model_stages(cfg):
        out += [f"stages.{name} (backend {stage.backend}): {m}" for m in missing_packages(name, _stage_spec(stage))]
    return out


def _local_model_stages(cfg: RunConfig) -> list[tuple[str, StageConfig]]:
    """(name, config) of the model stages whose workers use the driver's environment (no runtime_env):
    what this Python lacks, they lack too."""
    from operators.backends.base import MODEL_BACKENDS

    out = []
    for name in STAGE_ORDER:
        stage = getattr(cfg.stages, name, None)
        if stage is not None and not stage.runtime_env and stage.backend in MODEL_BACKENDS.get(name, {}):
            out.append((name, stage))
    return out


def offline_hub_models(cfg: RunConfig) -> list[str]:
    """The model stages that cannot load their hub model offline (backends.base.offline_hub_model),
    one line each. Stages with a runtime_env are left out, as for missing packages."""
    from operators.backends.base import offline_hub_model

    found = (offline_hub_model(name, _stage_spec(stage)) for name, stage in _local_model_stages(cfg))
    return [why for why in found if why]


def local_cpus(cfg: RunConfig) -> float:
    """The CPUs a private local Ray of this config has: ray.num_cpus, else this process's CPUs (its
    affinity mask, as Ray counts them outside a container's quota)."""
    if cfg.ray.num_cpus:
        return float(cfg.ray.num_cpus)
    return float(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@functools.cache
def local_gpus() -> float:
    """The GPUs a private local Ray would find, by Ray's own detection (its accelerator manager for
    "GPU", capped by CUDA_VISIBLE_DEVICES); inf when that cannot be known (then Ray's count, once it
    has started, is checked: check_resources)."""
    try:
        from ray._private import accelerators

        manager = accelerators.get_accelerator_manager_for_resource("GPU")
        n = manager.get_current_node_num_accelerators()
        visible = manager.get_current_process_visible_accelerator_ids()
        return float(n if visible is None else min(n, len(visible)))
    except Exception:  # noqa: BLE001 — a Ray without this internal API: leave it to check_resources
        return float("inf")


def local_resource_problems(cfg: RunConfig) -> list[str]:
    """resource_problems of the CPUs and GPUs a local run would have, before Ray starts (QA: the CPUs
    were checked here and the GPUs only after Ray had started, leaving a root with run.json behind)."""
    return cfg.resource_problems(local_cpus(cfg), local_gpus())


def init_ray(cfg: RunConfig, address: str | None = None) -> None:
    import ray

    if ray.is_initialized():
        return
    address = address or cfg.ray.address or os.environ.get("RAY_ADDRESS")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    # Ray puts the driver's working directory first on its workers' sys.path (and a local Ray's
    # workers start in it), so a `pipeline/` or `operators/` folder there (another checkout, a
    # project of one's own) was what the workers imported, not the code the driver runs. During
    # ray.init the working directory is the folder holding this very package; every path the
    # workers get is absolute (with_absolute_paths), so nothing else depends on it.
    here, home = os.getcwd(), str(Path(__file__).resolve().parents[1])
    os.chdir(home)
    try:
        with _signal_handlers_kept_in_ray_init():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                os.environ.setdefault("RAY_AUTH_MODE", "disabled")
                # "local" always starts a private Ray, never joins one started elsewhere on this machine.
                started: list[int] = []
                with _ray_processes_in_a_group_of_their_own(started):
                    try:
                        ray.init(
                            address="local",
                            num_cpus=cfg.ray.num_cpus,
                            include_dashboard=False,
                            log_to_driver=False,
                            configure_logging=False,
                            object_store_memory=object_store_bytes(),
                        )
                    except Exception as e:
                        _stop_a_failed_start(started)
                        # Ray's own start failed (under `ulimit -v`: "The current node timed out during
                        # startup", a traceback and "internal error, a bug", exit 3; QA)
                        if "timed out during startup" not in str(e) and not type(e).__module__.startswith("ray"):
                            raise
                        raise RayStartError(
                            f"Ray could not start on this machine ({error_line(e)}): short of memory (a `ulimit -v`, "
                            "a container's limit, a full /dev/shm) or its ports taken? Ray's logs: "
                            "/tmp/ray/session_latest/logs"
                        ) from None
    finally:
        os.chdir(here)


@contextlib.contextmanager
def _signal_handlers_kept_in_ray_init():
    """A SIGTERM while Ray starts (QA: about 4-7 s into a run) aborted the driver (exit 134, a C++
    "*** SIGTERM received" trace) or left Ray's agents running: ray.init sets a SIGTERM handler of
    its own first (sys.exit, in the middle of its start), and the driver's core worker installs the
    C++ failure-signal handler, which takes SIGTERM before Python does. Within this block, in the
    driver's process only (workers keep their crash traces), Ray's C++ handler is left out and, where
    the caller set a SIGTERM handler (runner.run sets its stop handler before ray.init), ray.init's
    Python one is not set: the run is asked to stop and Ray finishes starting before it is stopped.
    Ray 2.60's names; on another Ray nothing is changed."""
    try:
        import ray._private.ray_constants as ray_constants
        import ray._private.utils as ray_utils
    except ImportError:
        yield
        return
    saved_flag = getattr(ray_constants, "RAY_DISABLE_FAILURE_SIGNAL_HANDLER", None)
    saved_setter = getattr(ray_utils, "set_sigterm_handler", None)
    if saved_flag is not None:
        ray_constants.RAY_DISABLE_FAILURE_SIGNAL_HANDLER = True
    caller_set = threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) not in (
        signal.SIG_DFL,
        signal.SIG_IGN,
        None,
    )
    if saved_setter is not None and caller_set:
        ray_utils.set_sigterm_handler = lambda handler: None  # the caller's handler stays
    try:
        yield
    finally:
        if saved_flag is not None:
            ray_constants.RAY_DISABLE_FAILURE_SIGNAL_HANDLER = saved_flag
        if saved_setter is not None:
            ray_utils.set_sigterm_handler = saved_setter


OBJECT_STORE_SHARE_OF_LIMIT = 4
"""Under a virtual-memory limit a private Ray's object store is at most this fraction (1/n) of it."""


def object_store_bytes() -> int | None:
    """The object store of a private Ray: None (Ray's own default) unless the process has a virtual-memory
    limit (`ulimit -v`, RLIMIT_AS), then at most a quarter of that limit. Every Ray process maps the whole
    store: Ray's default (30 % of the machine's memory, 7.4 GB here) under `ulimit -v 8000000` crashed the
    workers as they mapped it, and ray.init waited for ever in its core worker's connect, where no signal
    reaches Python (QA; a 2 GB store starts in 7 s under the same limit)."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError):
        return None
    if soft == resource.RLIM_INFINITY or soft <= 0:
        return None
    return max(int(min(soft // OBJECT_STORE_SHARE_OF_LIMIT, _ray_default_store())), 75 * 1024**2)  # Ray's minimum


def _ray_default_store() -> int:
    """The object store Ray would give a private node here: its own rule on the memory it counts available
    (a container's cgroup limit included, which psutil does not see: review), by Ray 2.60's names; without
    them 30 % of psutil's available memory (Ray's proportion, without its /dev/shm cap)."""
    try:
        from ray._private.utils import estimate_available_memory, resolve_object_store_memory

        return int(resolve_object_store_memory(estimate_available_memory()))
    except Exception:  # noqa: BLE001 — another Ray
        import psutil

        return int(0.3 * psutil.virtual_memory().available)


def _stop_a_failed_start(started: list[int]) -> None:
    """After a private ray.init failed: Ray's own shutdown, then SIGKILL to each process it had started
    (GCS, raylet: each leads its own group, _ray_processes_in_a_group_of_their_own), to their groups (the
    raylet's agents are in its group) and to their descendants (Ray's workers lead groups of their own).
    QA: a start that timed out left the raylet's ray::DashboardAgent and RuntimeEnvAgent running after
    lift3d had exited."""
    import psutil
    import ray

    family: set[int] = set()
    for pid in started:  # before anything is killed: a dead parent's children are init's
        try:
            family.update(c.pid for c in psutil.Process(pid).children(recursive=True))
        except psutil.Error:
            pass
    try:
        ray.shutdown()
    except Exception:  # noqa: BLE001, S110 — what it left is killed below either way
        pass
    for pgid in started:
        try:
            os.killpg(pgid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    for pid in family:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


@contextlib.contextmanager
def _ray_processes_in_a_group_of_their_own(started: list[int] | None = None):
    """The processes a local ray.init starts (GCS, raylet, and through the raylet the workers) in a
    process group of their own, not the driver's: a terminal's SIGHUP or a `kill -TERM -- -PGID` (a
    closed terminal, a dropped ssh session, a supervisor stopping the job's group) reached them too,
    and while Ray started or before the first commit the driver then lost its GCS (QA: a 60 s hang
    ending in "Failed to connect to GCS", exit 1, no end journaled; or "Failed to start GCS", exit 3).
    They block SIGINT already (Ray's own rule: Ctrl-C is the driver's to handle), and die with the
    driver's thread as before (Ray's kernel fate-sharing, PR_SET_PDEATHSIG). Linux only: elsewhere Ray
    cleans up through a reaper process that kills its own process group, which must stay theirs.
    `started` gets the pid (= process group) of each process started. Ray 2.60's name
    (ray._private.services.ConsolePopen); on another Ray nothing is changed."""
    try:
        import ray._private.services as ray_services
    except ImportError:
        yield
        return
    saved = getattr(ray_services, "ConsolePopen", None)
    if saved is None or not sys.platform.startswith("linux") or not isinstance(saved, type):
        yield
        return

    class OwnGroupPopen(saved):
        def __init__(self, *args, **kwargs):
            then = kwargs.get("preexec_fn")

            def own_group() -> None:  # Popen's process_group= is Python 3.11's; this is any Python's
                os.setpgid(0, 0)
                if then is not None:
                    then()

            kwargs["preexec_fn"] = own_group
            super().__init__(*args, **kwargs)
            if started is not None:
                started.append(self.pid)

    ray_services.ConsolePopen = OwnGroupPopen
    try:
        yield
    finally:
        ray_services.ConsolePopen = saved


CLUSTER_PROBE_S = 5.0


def check_cluster_reachable(address: str, timeout_s: float = CLUSTER_PROBE_S) -> None:
    """Unreachable (a ConnectionError: one line, exit 1) when nothing listens at a cluster address, before anything is
    written: ray.init retried a wrong address for minutes, printing Ray's GCS warnings every ~40 s,
    after the root's run.json was made (QA). HEAD:PORT is the GCS (6379 when no port is given),
    ray://HEAD:PORT Ray Client; "auto" and "local" are Ray's to resolve."""
    import socket

    text = address.strip()
    if text.lower() in ("auto", "local"):
        return
    hostport = (text.split("://", 1)[1] if "://" in text else text).rstrip("/")
    host, sep, port = hostport.rpartition(":")
    bare_ipv6 = hostport.count(":") > 1 and not hostport.startswith("[")  # ::1: no port
    if not sep or "]" in port or bare_ipv6:  # no port (a bracketed IPv6 literal's colons are inside them)
        host, port = hostport, "10001" if text.startswith("ray://") else "6379"
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            return
    except ValueError:
        why = f"{port!r} is no port number"
    except socket.gaierror:
        why = f"no host {host!r} (not found)"
    except TimeoutError:
        why = f"no answer from {host}:{port} in {timeout_s:.0f} s"
    except OSError as e:
        why = f"{host}:{port} {(e.strerror or str(e)).lower()}"
    from pipeline.run_errors import Unreachable

    raise Unreachable(
        f"cannot reach a Ray cluster at {address}: {why}. Give the head's GCS address (HEAD:6379, as `ray start "
        "--head` prints it); nothing was written"
    )


def _stage_groups(cfg: RunConfig) -> list[list[str]]:
    """Configured stages in pipeline order; consecutive model stages sharing an `actor_group`
    form one group (one actor), every other stage is a group of its own."""
    groups: list[list[str]] = []
    last = None
    for name in STAGE_ORDER:
        st = getattr(cfg.stages, name)
        if st is None:
            continue
        group = st.actor_group if st.backend not in TASK_BACKENDS else None
        if group is not None and group == last:
            groups[-1].append(name)
        else:
            groups.append([name])
        last = group
    return groups


def check_resources(cfg: RunConfig) -> None:
    """Refuse a config whose actor pools cannot be placed on this Ray cluster (instead of hanging)."""
    import ray

    total = ray.cluster_resources()
    problems = cfg.resource_problems(float(total.get("CPU", 0)), float(total.get("GPU", 0)))
    if problems:
        raise ConfigError("the config asks for resources this Ray cluster lacks:\n  " + "\n  ".join(problems))


_STEP_NAMES = {_fetch: "fetch", _decode: "decode", _lift_write: "lift"}


def _steps_name(steps: list) -> str:
    """How failure reasons and crash records name a map_batches of task steps: `fetch+decode+lift`."""
    return "+".join(kw["name"] if fn is _run_stage else _STEP_NAMES[fn] for fn, kw in steps)


def build_dataset(cfg: RunConfig, plan: InputPlan, run_id: str = ""):
    """The Ray Dataset whose rows are (image_id, status, reason, elsewhere, skipped, marker: the
    commit marker of the row's batch) once every scene is committed; run_id names this run in its
    commit markers and crash records."""
    import ray

    bs = cfg.ray.rows_per_block
    so = cfg.storage_options
    categories, attempts = plan.categories, plan.attempts
    if plan.table is not None:
        ds = ray.data.from_arrow(plan.table)
        ds = ds.repartition(target_num_rows_per_block=bs)
    else:
        ds = ray.data.from_items([{"path": p} for p in plan.shards])
        ds = ds.map_batches(_read_shards, batch_size=1, batch_format="numpy", fn_kwargs={"storage_options": so})
        if plan.skip:
            ref = ray.put(pa.array(list(plan.skip), pa.string()))
            ds = ds.map_batches(_drop_ids, batch_size=None, batch_format="pyarrow", fn_kwargs={"skip": ref})
        if cfg.limit is not None:
            ds = ds.limit(cfg.limit)
        ds = ds.repartition(target_num_rows_per_block=bs)
    steps: list = [
        # base_dir: for an index's relative paths; max_bytes: no file larger than an image decode accepts
        (
            _fetch,
            {
                "storage_options": so,
                "base_dir": os.getcwd(),
                "max_bytes": max_file_bytes(cfg.decode.max_pixels),
                "retry_s": cfg.ray.storage_retry_s,
                "file_columns": file_columns(cfg),
            },
        ),
        (_decode, {"max_pixels": cfg.decode.max_pixels, "resize_above_pixels": cfg.decode.resize_above_pixels}),
    ]

    def task_steps(ds):
        guard = StepGuard(_steps_name(steps), cfg.output, so, cfg.ray.storage_retry_s, run_id)
        kwargs = {"steps": list(steps), "guard": guard, "heap_keep_mib": cfg.ray.heap_keep_mib}
        return ds.map_batches(_run_steps, batch_size=bs, batch_format="numpy", fn_kwargs=kwargs)

    actors = False
    for names in _stage_groups(cfg):
        stage = getattr(cfg.stages, names[0])
        specs = [_stage_spec(getattr(cfg.stages, n)) for n in names]
        if stage.backend in TASK_BACKENDS:
            steps.append((_run_stage, {"name": names[0], "spec": specs[0]}))
            continue
        actors = True
        if steps:
            ds, steps = task_steps(ds), []
        r = stage.resources
        ds = ds.map_batches(
            _ModelStage,
            batch_size=stage.batch_size,
            batch_format="numpy",
            fn_constructor_kwargs={
                "names": names,
                "specs": specs,
                "output": cfg.output,
                "storage_options": so,
                "retry_s": cfg.ray.storage_retry_s,
                "max_crashes": MAX_CRASHES,
                "restart_after": cfg.ray.restart_worker_after,
                "run_id": run_id,
                "heap_keep_mib": cfg.ray.heap_keep_mib,
            },
            compute=ray.data.ActorPoolStrategy(size=r.concurrency),
            num_gpus=r.num_gpus,
            num_cpus=r.num_cpus,
            # Ray Data restarts an actor whose process died and retries its batch (its defaults for
            # actor pools: max_restarts=-1, max_task_retries=-1); the retry then isolates the image
            # that killed it (see _ModelStage), so the retries end after at most MAX_CRASHES deaths
            # per image. Passing the two through **ray_remote_args is deprecated (gone in Ray 2.64).
            runtime_env=stage.runtime_env or None,
        )
    lift_kwargs = {
        "categories": categories,
        "fusion_method": cfg.fusion.method,
        "fusion_trim": cfg.fusion.trim,
        "filters": cfg.filters.model_dump(),
    }
    write_kwargs = {
        "output": cfg.output,
        "storage_options": so,
        "lift_kwargs": lift_kwargs,
        "attempts": attempts,
        "config_hash": plan.summary.config_hash,
        "run_id": run_id,
        "retry_s": cfg.ray.storage_retry_s,
    }
    steps.append((_lift_write, write_kwargs))
    ds = task_steps(ds)
    if not actors:
        # Only tasks, whose blocks are rows and results (the scenes go to the output root, never to the
        # object store). Ray Data's per-operator reservations bound the object store memory an operator
        # may fill ahead of the next (decoded images ahead of a model's actors); here they only held
        # CPUs back from the write tasks: warm jobs of 128 images on 2 CPUs, alternating in one Ray,
        # 32.5-36.5 images/s with them, 35.6-40.0 without (docs/benchmarks.md, fifteenth session).
        # Set on this dataset's own context, not the process's.
        ds.context.op_resource_reservation_enabled = False
    # The streaming repartition cuts its input into blocks in a task, a generator that Ray Data lets run
    # only 2 blocks ahead of the executor (DataContext._max_num_blocks_in_streaming_gen_buffer): paused
    # there it keeps its CPU, so on 2 CPUs the second task-steps task of a job started 0.55 s after the
    # first (0.22 s with 64), and a probe of 4 096 blocks of 10 ms ran 0.47 tasks at once on average
    # (0.89 with 64 blocks, 0.98 with 1 024 or no limit; docs/benchmarks.md, sixteenth session). Its
    # blocks are rows of the plan (tens of KiB each): STREAM_BUFFER_BLOCKS of them are little memory. The
    # other operators' tasks yield one block per batch (a shard read: one per 128 MiB), unaffected.
    if hasattr(ds.context, "_max_num_blocks_in_streaming_gen_buffer"):  # Ray Data's private knob (2.60)
        ds.context._max_num_blocks_in_streaming_gen_buffer = STREAM_BUFFER_BLOCKS
    return ds


def run(
    cfg: RunConfig,
    retry_failed: bool = False,
    force_config: bool = False,
    address: str | None = None,
    progress: bool = True,
    warn: Callable[[str], None] | None = None,
) -> RunSummary:
    """Lift every not-yet-committed image of the config's source; returns the run's summary.
    warn: told of anything the user should know before the run goes on (another live run, source
    entries left out)."""
    t0 = time.time()
    check_columns(cfg)
    local = not (address or cfg.ray.address or os.environ.get("RAY_ADDRESS"))
    missing = missing_backend_packages(cfg) if local else []  # a cluster's workers may have what we lack
    if missing:
        # Found by the actors, each start failed with a page of Ray tracebacks, 15-40 s in.
        raise ConfigError("a model stage's package is not installed here:\n  " + "\n  ".join(missing))
    offline = offline_hub_models(cfg) if local else []  # a cluster's workers have caches of their own
    if offline:
        from operators.backends.base import BackendUnavailable

        raise BackendUnavailable("; ".join(offline))
    if local and (problems := local_resource_problems(cfg)):
        # before Ray starts and anything is written (check_resources, after ray.init, left a root
        # with run.json and an error journal behind; QA)
        raise ConfigError("the config asks for resources this machine lacks:\n  " + "\n  ".join(problems))
    if not local:
        check_cluster_reachable(address or cfg.ray.address or os.environ["RAY_ADDRESS"])
    plan = plan_input(cfg, retry_failed, force_config)
    cfg = plan.cfg  # as the rows: the workers get absolute paths only
    summary = plan.summary
    for note in plan.notes:  # what the source left out, which no row records
        if warn is not None:
            warn(note)
    if plan.n_todo == 0:
        # A run killed in its end-of-run compaction left the markers of a finished root: fold them
        # now, or no later run would (each would have nothing to do).
        root = open_root(cfg.output, cfg.storage_options, cfg.ray.storage_retry_s)
        mine = _journal_nothing_to_do(root, summary, retry_failed, plan.forced, t0, cfg.source.model_dump(mode="json"))
        return _tidy_up(root, mine, summary, t0)
    root = open_root(cfg.output, cfg.storage_options, cfg.ray.storage_retry_s)
    source = cfg.source.model_dump(mode="json")
    journal = RunJournal.start(root, summary.config_hash, plan.n_todo, retry_failed, plan.forced, t0, source)
    # A stop counts what committed after it, once Ray is down: on a root without retries, so that a Ctrl-C
    # while the store is away never waits out ray.storage_retry_s for the count (test_store_outage.py).
    # The markers the plan read are not this run's: a marker committed since then by another driver is
    # told apart by its writer.
    log = CommitLog(open_root(cfg.output, cfg.storage_options))
    late = _LateCommits(log, journal, set(plan.markers), set())
    runs = read_journal(root)
    older = sorted({int(r.get("outputs_rev", 1)) for r in runs if _wrote(r)} - {OUTPUTS_REV})
    if older and warn is not None:
        warn(
            f"note: this root holds scenes written at outputs revision {', '.join(map(str, older))}; this lift3d "
            f"writes revision {OUTPUTS_REV} (what changed: pipeline/writer.py OUTPUTS_REV). The config is the same, "
            "but scenes of the two revisions may differ; each scene's camera.json names its revision."
        )
    others = other_live_runs(runs, journal.doc)
    if others and warn is not None:
        desc = "; ".join(
            f"started {format_time(r['started_at'])} by pid {r.get('pid')} on {r.get('host')}" for r in others
        )
        warn(
            f"warning: {len(others)} other run(s) of this root have no recorded end ({desc}). If one is still "
            "running, both lift the same images and the first commit of each batch wins; the other's work is "
            "counted as done elsewhere. Stop one of them unless that is what you want."
        )
    outcome, error = "error", ""
    stop = _StopRequest()
    streak = _Streak(cfg.ray.max_error_streak)
    previous: dict = {}
    try:
        main = threading.current_thread() is threading.main_thread()
        if main:
            # Ctrl-C and SIGTERM (a scheduler, `kill`) only ask the run to stop; the driver stops at
            # its next check (within half a second) and the journal records it. Raised wherever
            # the signal landed, a KeyboardInterrupt could fire inside logging's fork handlers while
            # Ray started its processes: swallowed there, with the logging lock left held, the run
            # hung. A second signal raises at once. A signal the run was started with ignored stays
            # ignored, as SIGHUP under nohup: a script's background job (`lift3d run ... &`) has SIGINT
            # ignored, and a Ctrl-C or `kill -INT` in its first seconds did nothing, later it stopped
            # the run (QA). SIGTERM stops such a job.
            # A closed terminal or a dropped ssh session (SIGHUP) stops the run as SIGTERM does, also
            # while Ray starts: it ended with 129, no end journaled and Ray's processes orphaned. Under
            # nohup (SIGHUP ignored) the run goes on, as asked.
            hup = getattr(signal, "SIGHUP", None)
            for sig in (signal.SIGINT, signal.SIGTERM, hup):
                # SIGTERM before ray.init: Ray's own handler is not set there (_signal_handlers_kept_in_ray_init).
                if sig is not None and signal.getsignal(sig) is not signal.SIG_IGN:
                    previous[sig] = signal.signal(sig, stop.handler)
        init_ray(cfg, address)
        for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):  # again, should a Ray set its own
            if main and sig in previous:
                signal.signal(sig, stop.handler)
        stop.check()
        check_resources(cfg)
        ds = build_dataset(cfg, plan, run_id=journal.path)
        stop.check()
        bar = _progress(plan.n_todo) if progress else None
        try:
            # No prefetching: a write task's result reaches the driver when it commits (with one batch
            # prefetched, each waited for the next task), so the bar and the journal keep up.
            batches = ds.iter_batches(batch_size=None, batch_format="numpy", prefetch_batches=0)

            def tick() -> None:
                stop.check()
                journal.look_for_root()
                journal.beat()
                if journal.root_gone:
                    raise RootGone(
                        f"the output root {cfg.output} lost its run.json mid-run (deleted, or its file system "
                        "unmounted or replaced): stopped, so that nothing more is written into a folder that is not "
                        "the root. Put the root back (or mount it again) and rerun the same command to resume; "
                        "a root deleted on purpose: start again in a new or empty folder"
                    )

            # closed at once when the loop stops early, so the dataset's execution ends with it
            ended = threading.Event()
            with contextlib.closing(_watch(batches, cfg.ray.stall_timeout_s, tick, ended)) as results:
                for out in results:
                    # Each row names its task's marker: Ray may hand two tasks' blocks over as one batch,
                    # whose ids made a key of no marker (a stopped run then counted all its commits as
                    # late ones: "16 more committed ... lifted 22 and failed 2" of 16 images).
                    late.received.update(str(m) for m in set(out["marker"]))
                    rows = zip(out["image_id"], out["status"], out["reason"], out["elsewhere"], strict=True)
                    for image_id, status, reason, elsewhere in rows:
                        if elsewhere:  # committed by another driver meanwhile
                            summary.skipped_done += 1
                            summary.done_elsewhere += 1
                        elif status == "ok":
                            summary.ok += 1
                        else:
                            summary.failed += 1
                            summary.failures[str(reason)] += 1
                            summary.failed_again += image_id in plan.attempts
                            summary.unexpected += failed_unexpectedly(reason)
                        if not elsewhere:
                            streak.see(str(status), reason)
                    for text in out["skipped"]:
                        if text:
                            summary.skip(text.split("\n"))
                    if bar is not None:
                        bar[0].update(bar[1], advance=len(out["status"]), ok=summary.ok, failed=summary.failed)
                    if streak.tripped():
                        outcome = "stopped: error streak"
                        # The execution ends before run returns: left to end with the next batch the
                        # helper took, it went on failing images into the root behind the caller's back
                        # (a retry in the same process saw 8 of them "done elsewhere", CI).
                        results.close()
                        until = time.monotonic() + STREAK_END_S
                        while not ended.wait(POLL_S) and not stop.requested and time.monotonic() < until:
                            pass  # a Ctrl-C meanwhile ends the wait (a second one raises at once)
                        summary.wall_s = time.time() - t0
                        raise ErrorStreak(streak.message(cfg.output), summary)
        finally:
            if bar is not None:
                bar[0].stop()
        outcome = "finished"
    except (KeyboardInterrupt, SystemExit) as e:
        # A SystemExit(15) is a SIGTERM while Ray started under ray.init's own handler (kept out of
        # Ray 2.60's start: _signal_handlers_kept_in_ray_init), which exits with the signal's number;
        # it was journaled as an error and ended with exit 15 and no message (QA). Any other exit is
        # not ours to reinterpret.
        if isinstance(e, SystemExit) and e.code != signal.SIGTERM:
            raise
        outcome = "interrupted"
        summary.wall_s = time.time() - t0
        raise Interrupted(summary, late) from None
    except StallError:
        outcome = "stalled"
        raise
    except RootGone:
        outcome = "stopped: root gone"
        raise
    except Exception as e:
        if outcome == "error":  # what ended it, for `lift3d status` (days later, on another machine)
            error = journal_error(e)
        raise
    finally:
        for sig, handler in previous.items():  # None: a handler not set from Python; the default then
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        try:
            if not journal.root_gone:  # its end record would make a folder of the root again
                journal.end(outcome, summary.ok, summary.failed, time.time() - t0, error, summary.skipped_counts())
        except (KeyboardInterrupt, SystemExit):
            # A second signal while the end record waits for a store that is away: the record is let go,
            # and the run ends as it was ending (it ended as "interrupted before the run started", QA).
            if outcome == "finished":
                summary.wall_s = time.time() - t0
                raise Interrupted(summary) from None
    return _tidy_up(root, journal.doc, summary, t0, clear_crashes=True)


def journal_error(e: BaseException) -> str:
    """The journal's line for the exception that ended a run: what the command printed for it (a model
    stage that could not start, an object-store failure, a task's OSError), else error_line."""
    from pipeline.run_errors import model_load_error, ray_died, storage_error, stray_deaths, task_os_error

    if (msg := stray_deaths(e) or ray_died(e)) is not None:
        return f"stopped: {msg}"[:300]
    if (msg := model_load_error(e)) is not None:
        return f"a model stage could not start: {msg}"[:300]
    if (msg := storage_error(e)) is not None:
        return msg[:300]
    if (failed := task_os_error(e)) is not None:
        return f"a task failed with {failed[0]}"[:300]
    return error_line(e)


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def error_line(e: BaseException) -> str:
    """One line naming an exception that ended a run: its type and first line, or, for a Ray task's
    error (whose first lines name Ray's wrappers), the last `Name: message` line of its traceback."""
    text = _ANSI.sub("", getattr(e, "traceback_str", None) or str(e))  # Ray colours its tracebacks
    if type(e).__module__.startswith("ray."):
        named = [ln.strip() for ln in text.splitlines() if re.match(r"^\s*[\w.]+(Error|Exception|Exit)\b.*: ", ln)]
        if named:
            return named[-1][:300]
    lines = _ANSI.sub("", str(e)).strip().splitlines() or [""]
    first = lines[0]
    if first.endswith(":") and len(lines) > 1:  # "... lacks:" and the list under it (QA: status showed the colon)
        first = f"{first} {' '.join(line.strip() for line in lines[1:])}"
    return f"{type(e).__name__}: {first}"[:300]


def _journal_nothing_to_do(
    root, summary: RunSummary, retry_failed: bool, forced: bool, t0: float, source: dict | None = None
) -> dict:
    """Journal a run that found nothing to do, started and finished at once, so `lift3d status`
    shows it as the last run (it kept showing the kill before it, QA). A root this process cannot
    write to (someone checking a finished root) is no reason to fail: then nothing is journaled."""
    try:
        journal = RunJournal.start(root, summary.config_hash, 0, retry_failed, forced, t0, source)
    except Exception:  # noqa: BLE001 - the journal is a record; the run had nothing to do either way
        return {}
    journal.end("finished", 0, 0, time.time() - t0)
    return journal.doc


def _tidy_up(root, mine: dict, summary: RunSummary, t0: float, clear_crashes: bool = False) -> RunSummary:
    """The end of a run that did its work, or had none to do: the crash records older jobs left
    (clear_crashes, after a run that finished every batch) and compaction (compact_if_alone), whose
    minutes on a large root a Ctrl-C may cut short without losing anything."""
    try:
        if clear_crashes:
            clear_stale_crash_records(root, before=t0)
        compact_if_alone(root, mine)
    except KeyboardInterrupt:
        summary.wall_s = time.time() - t0
        raise Interrupted(summary) from None
    summary.wall_s = time.time() - t0
    return summary


def compact_if_alone(root, mine: dict) -> bool:
    """Fold the markers (and likewise the index parts, which report, export and eval read) into one
    file each once there are COMPACT_AT of them: many small markers make a start slow (~0.4 ms
    each). Not while another run lives (other_live_runs): its tasks look for their batch's own
    marker to tell what is committed, and would lift a compacted batch again. True if it ran."""
    if other_live_runs(read_journal(root), mine):
        return False
    log = CommitLog(root)
    if len(log.marker_files()) >= COMPACT_AT:
        log.compact()
    if sum(p.startswith(f"{INDEX_DIR}/part-") for p in root.list(INDEX_DIR)) >= COMPACT_AT:
        compact_index(root)
    return True


RUNS_DIR = "_runs"


@dataclass
class RunJournal:
    """One file per `lift3d run` under `_runs/`: when it started, with which config hash (and
    whether --force-config let it continue a root of another config), how much it had to do, and,
    once it ends, how it ended and what it committed. `lift3d status` reads the latest for the rate
    and lists the configs a root was written with. A job killed outright leaves no end; while a run
    lasts it rewrites `alive_at` every HEARTBEAT_S, so other runs can tell a live one from that."""

    root: object
    path: str
    doc: dict
    _beat_at: float = 0.0
    _beating: threading.Thread | None = None  # the beat being written, if any
    root_gone: bool = False  # run.json vanished mid-run (the root deleted, its file system unmounted)
    _looked_at: float = 0.0
    _missed: int = 0  # local looks in a row that found no run.json

    @classmethod
    def start(
        cls, root, config_hash: str, todo: int, retry_failed: bool, forced: bool, t0: float, source: dict | None = None
    ):
        """source: the run's source (its config's, paths absolute): a --force-config run's may be
        another than run.json's, and `lift3d status` counts what remains against the latest run's."""
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(t0)) + f"{t0 % 1:.3f}"[1:]
        doc = {
            "started_at": t0,
            "config_hash": config_hash,
            "forced": forced,
            "retry_failed": retry_failed,
            "todo": todo,
            "host": platform.node(),
            "pid": os.getpid(),
            "outputs_rev": OUTPUTS_REV,
        }
        if source is not None:
            doc["source"] = source
        journal = cls(root, f"{RUNS_DIR}/{stamp}Z-{os.getpid()}.json", doc, _beat_at=t0)
        journal._write()
        return journal

    def end(
        self, outcome: str, ok: int, failed: int, wall_s: float, error: str = "", skipped: dict | None = None
    ) -> None:
        """error: what ended a run whose outcome is "error" (`lift3d status` shows it). skipped:
        RunSummary.skipped_counts, when annotations were not lifted."""
        self.doc.update({"ended_at": time.time(), "outcome": outcome, "ok": ok, "failed": failed, "wall_s": wall_s})
        if error:
            self.doc["error"] = error
        if skipped:
            self.doc["skipped_annotations"] = skipped
        # A beat still on its way would land after the end and hide it: waited for, as long as the end.
        beating = self._beating is not None and self._beating.is_alive()
        if beating:
            self._beating.join(END_RETRY_S)
        within(lambda: self._write(quiet=True, retry_s=END_RETRY_S), END_RETRY_S + END_CALL_S)
        if beating and not self._beating.is_alive():  # it landed while the end was written: the end again, last
            within(lambda: self._write(quiet=True, retry_s=0.0), END_CALL_S)

    def recount(self, ok: int, failed: int) -> None:
        """Correct an ended run's counts (Interrupted.late_commits): one try, never retried."""
        self.doc.update(ok=ok, failed=failed)
        within(lambda: self._write(quiet=True, retry_s=0.0), END_CALL_S)

    def beat(self) -> None:
        """Record that the run is alive, at most every HEARTBEAT_S: one try, never retried, in a thread
        of its own (one at a time). The driver beats between its stop checks: a beat retried for
        ray.storage_retry_s while the store was away held a Ctrl-C for as long (5-10 minutes at the
        default, QA), and one try on a store that accepts connections and never answers still held it
        ~80 s (botocore's attempts); a lost beat costs nothing."""
        now = time.time()
        if now - self._beat_at < HEARTBEAT_S or (self._beating is not None and self._beating.is_alive()):
            return
        self._beat_at = now
        self.doc["alive_at"] = now
        data = self._bytes()  # here: the driver changes the doc while the thread writes
        self._beating = threading.Thread(target=self._beat_write, args=(data,), daemon=True, name="lift3d-beat")
        self._beating.start()

    def _beat_write(self, data: bytes) -> None:
        """A beat, unless the root lost its run.json: writing it then made a bare folder of a deleted root
        (the workers went on writing scenes and markers into it, and the run ended "finished", QA)."""
        once = self._root_retried(0.0)  # one try, as the beat's write: retried, a store away held the beats
        try:
            # asked twice a second apart: a store's one odd answer must not stop a job of days
            gone = not once.exists(RUN_JSON) and (time.sleep(1.0) or not once.exists(RUN_JSON))
        except Exception:  # noqa: BLE001 — a store that will not say: no verdict, the beat as always
            gone = False
        if gone:
            self.root_gone = True
            return
        self._write(quiet=True, retry_s=0.0, data=data)

    def _root_retried(self, retry_s: float | None):
        """The root, with its calls retried at most retry_s (None: as the root's own ray.storage_retry_s)."""
        if retry_s is None or retry_s >= self.root.retry_s:
            return self.root
        root = copy.copy(self.root)
        root.retry_s = retry_s
        return root

    def look_for_root(self) -> None:
        """On a local root, whether run.json is still there, at most every ROOT_LOOK_S (a stat); an
        object store's is asked with each beat (_beat_write)."""
        now = time.monotonic()
        if not getattr(self.root, "is_local", False) or now - self._looked_at < ROOT_LOOK_S:
            return
        self._looked_at = now
        # missed twice in a row (ROOT_LOOK_S apart): a network file system's one failed stat must not stop a run
        self._missed = 0 if os.path.isfile(self.root.path(RUN_JSON)) else self._missed + 1
        self.root_gone = self.root_gone or self._missed >= 2

    def _bytes(self) -> bytes:
        return json.dumps(self.doc, indent=1).encode()

    def _write(self, quiet: bool = False, retry_s: float | None = None, data: bytes | None = None) -> None:
        """quiet: a failed write is let go. The journal is a record, not the outputs: a storage blip
        (botocore's errors are not OSError) must neither stop a run nor mask how it ended. retry_s: at
        most this long retried while the store is away (the root's own ray.storage_retry_s if less)."""
        root = self._root_retried(retry_s)
        try:
            root.write_bytes_atomic(self.path, self._bytes() if data is None else data)
        except Exception:  # noqa: BLE001 — see the docstring
            if not quiet:
                raise


def within(fn, timeout_s: float, default=None):
    """fn() in a thread of its own, waited for at most timeout_s: its result, or `default` when it has
    not returned by then (it is let go: a daemon thread, gone with the process). Its exception is
    raised. For the records a stopping run writes to a store that may accept connections and never
    answer: one call there takes ~80 s (botocore's 5 attempts of a 15 s read timeout), and a Ctrl-C
    waited for each (QA: a stopped run exited minutes after the signal, as an error). The wait is
    interruptible: a second signal still ends the process."""
    box: dict = {}

    def call() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - raised in the caller's thread
            box["error"] = e

    t = threading.Thread(target=call, daemon=True, name="lift3d-within")
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        return default
    if "error" in box:
        raise box["error"]
    return box.get("value")


HEARTBEAT_S = 60.0
ROOT_LOOK_S = 2.0  # how often a run looks for its local root's run.json (RunJournal.look_for_root)
END_RETRY_S = 15.0
"""A run's end record is retried at most this long while the store is away: a stopped run (Ctrl-C) waited
the whole ray.storage_retry_s for it. Lost, `lift3d status` says the run has no end recorded."""
END_CALL_S = 10.0
"""How long a stopping run waits for one more record call (the end's last try, the count of late commits,
the journal's correction) on a store that does not answer (`within`)."""
STALE_S = 600.0
"""A run with no end whose last sign of life (alive_at, else started_at) is older is taken as killed."""


def _wrote(run: dict) -> bool:
    """Whether a journaled run may have committed scenes (a start that failed before any commit made
    none, nor did the runs of a root another config took over)."""
    if run.get("superseded"):
        return False
    return run.get("ended_at") is None or int(run.get("ok") or 0) > 0


def other_live_runs(runs: list[dict], mine: dict, now: float | None = None) -> list[dict]:
    """Journaled runs other than `mine` that may be running: no recorded end, and a sign of life
    (heartbeat, else start) within STALE_S; on this host, only if the process is alive."""
    now = time.time() if now is None else now
    out = []
    for r in runs:
        last = r.get("alive_at", r.get("started_at"))
        if not isinstance(last, int | float) or now - last > STALE_S:
            continue
        if r.get("ended_at") is not None or (r.get("pid"), r.get("started_at")) == (
            mine.get("pid"),
            mine.get("started_at"),
        ):
            continue
        if r.get("host") == platform.node() and isinstance(r.get("pid"), int) and not _pid_alive(r["pid"]):
            continue
        out.append(r)
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def format_time(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def read_journal(root) -> list[dict]:
    """The `_runs/` records of a root, oldest first (unreadable ones left out)."""
    runs = []
    for rel in root.list(RUNS_DIR):
        try:
            doc = json.loads(root.read_bytes(rel))
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and isinstance(doc.get("started_at"), int | float):
            runs.append(doc)
    return sorted(runs, key=lambda d: d["started_at"])


class StallError(RuntimeError):
    """No image finished within the stall timeout."""


class RayStartError(RuntimeError):
    """The run's private Ray did not start."""


class RootGone(RuntimeError):
    """The output root lost its run.json while the run wrote into it."""


class ErrorStreak(RuntimeError):
    """ray.max_error_streak images in a row failed unexpectedly; `summary` counts what the run committed."""

    def __init__(self, message: str, summary: RunSummary):
        super().__init__(message)
        self.summary = summary


def _all_unexpected(out: dict, live: list[int]) -> bool:
    errs = out.get("error")
    return errs is not None and all(failed_unexpectedly(errs[i]) for i in live)


def failed_unexpectedly(reason: str | None) -> bool:
    """Whether a failure is no fault of the image: an exception no rule foresaw (is_unexpected), or
    an image that kept killing its worker."""
    text = str(reason or "")
    return is_unexpected(text) or CRASHED in text


class _Streak:
    """Counts the images that failed unexpectedly (is_unexpected, or kept killing their worker)
    since the last image lifted, and stops the run at `limit` (0: never).

    One image's own fault (a missing or corrupt file, no valid depth) neither counts nor breaks
    the streak: a bug can hide between bad files. Images committed by another run are not seen.
    A job of a million images must not record every one as failed because of a bug, a broken
    model or device, or a full disk: the run stops with the cause instead.
    """

    def __init__(self, limit: int):
        self.limit = limit
        self.n = 0
        self.kinds: Counter = Counter()
        self.example: dict[str, str] = {}

    def see(self, status: str, reason: str | None) -> None:
        if status == "ok":
            self.n = 0
            self.kinds.clear()
            return
        if not failed_unexpectedly(reason):
            return
        text = str(reason)
        kind = reason_kind(text)
        self.n += 1
        self.kinds[kind] += 1
        self.example.setdefault(kind, text)

    def tripped(self) -> bool:
        return 0 < self.limit <= self.n

    def message(self, output: str = "ROOT") -> str:
        top = "\n".join(f"  ×{n}: {self.example[k]}" for k, n in self.kinds.most_common(3))
        return (
            f"stopped: {self.n} images failed unexpectedly with none lifted since the first of them "
            f"(ray.max_error_streak={self.limit}). That is a bug, a broken model or device, or a full disk, "
            f"not bad images:\n{top}\n"
            "Committed scenes are kept, and these images are recorded as failed: fix the cause, then rerun "
            f"with --retry-failed (lift3d status {output} --failed lists them). --set ray.max_error_streak=0 "
            "never stops."
        )


class Interrupted(KeyboardInterrupt):
    """The run was stopped (Ctrl-C, SIGTERM); `summary` counts what the driver saw committed, and
    `late_commits` (once Ray has stopped) adds the write tasks that committed after the driver stopped."""

    def __init__(self, summary: RunSummary, late: _LateCommits | None = None):
        super().__init__("interrupted")
        self.summary = summary
        self._late = late

    def late_commits(self) -> tuple[int, int]:
        """(lifted, failed) committed by this run's write tasks that the driver did not see: the tasks
        running when it stopped finish their commits while Ray stops (the run said "2 lifted", its
        journal 2, status "done 4", QA). Counted into `summary` and the journal; call it after Ray has
        stopped, when no task is left to commit. (0, 0) when none, or when the store cannot say."""
        if self._late is None:
            return 0, 0
        try:
            # A store that accepts and never answers held the stopped run ~80 s a call (within).
            ok, failed = within(self._late.count, 2 * END_CALL_S, (0, 0))
        except Exception:  # noqa: BLE001 - a store away at the end: the counts stay the driver's
            return 0, 0
        if ok or failed:
            self.summary.ok += ok
            self.summary.failed += failed
            self._late.journal.recount(self.summary.ok, self.summary.failed)
        return ok, failed


@dataclass
class _LateCommits:
    """The commit markers a stopped run's driver did not receive: those present now that were neither
    there at its start nor the result of a write task it saw, and that name this run as their writer."""

    log: CommitLog
    journal: RunJournal
    before: set[str]
    received: set[str]

    def count(self) -> tuple[int, int]:
        ok = failed = 0
        for marker in sorted(set(self.log.marker_files()) - self.before - self.received):
            if self.log.writer_of(marker) != self.journal.path:
                continue  # another run's (two drivers of one root)
            status = self.log.read_table(columns=["status"], paths=[marker])["status"].to_pylist()
            ok += status.count("ok")
            failed += len(status) - status.count("ok")
        return ok, failed


class _StopRequest:
    """Set by SIGINT/SIGTERM/SIGHUP during a run; `check` raises KeyboardInterrupt once it is set."""

    def __init__(self) -> None:
        self.requested = False

    def handler(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt  # asked twice: stop now, wherever the driver is
        self.requested = True

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt


POLL_S = 0.5
STREAK_END_S = 120.0
"""How long a run stopped by its error streak waits for its execution to end (the batch in flight to
reach the helper, which then closes the dataset's iterator)."""


def _watch(batches, timeout_s: float, check: Callable[[], None] = lambda: None, ended: threading.Event | None = None):
    """Yield from `batches`, raising StallError when none arrives for timeout_s seconds, and calling
    `check` (which may raise to stop) at least every POLL_S seconds. `ended` is set once the helper
    has closed `batches` (the execution is over).

    The iteration runs in a helper thread so the driver notices a stall (a wedged actor, a
    cluster without the resources a stage waits for) instead of hanging forever. When the driver
    stops early (a stall, a stop request, ray.max_error_streak), the helper closes `batches`,
    which ends its execution: left running, the dataset went on lifting (and failing) images into
    the root behind the caller's back, until the queue filled.
    """
    q: queue.Queue = queue.Queue(maxsize=4)
    done = object()
    halt = threading.Event()

    def put(item) -> bool:
        while not halt.is_set():
            try:
                q.put(item, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def pump() -> None:
        it = iter(batches)  # Ray Data's iterable makes a generator: closing it ends the execution
        try:
            for b in it:
                if not put(b):
                    break
            else:
                put(done)
        except BaseException as e:  # noqa: BLE001 - handed to the driver thread, re-raised there
            put(e)
        finally:
            try:
                close = getattr(it, "close", None)
                if close is not None:
                    close()
            finally:
                if ended is not None:
                    ended.set()

    threading.Thread(target=pump, daemon=True, name="lift3d-results").start()
    last = time.monotonic()
    try:
        while True:
            check()
            try:
                item = q.get(timeout=POLL_S)
            except queue.Empty:
                if time.monotonic() - last < timeout_s:
                    continue
                raise StallError(
                    f"no image finished in {timeout_s:.0f}s (ray.stall_timeout_s): a stage is stuck or waits for "
                    "resources the cluster lacks; committed images are kept, rerun to resume"
                ) from None
            last = time.monotonic()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        halt.set()


def _progress(total: int):
    from pipeline.progress import progress_bar

    return progress_bar("lifting", "img", total)


def failed_images(output: str, storage_options: dict | None = None) -> dict[str, str]:
    """image_id → reason of every image a root records as failed (and never lifted), by id. A root with
    no run (a mistyped path) raises ConfigError, as `status` does: an empty list read as "no failures" (QA)."""
    root = open_root(output, storage_options)
    if read_run_json(root) is None:
        raise ConfigError(no_run_json(root, output))
    state = CommitLog(root).load()
    return dict(sorted(state.failed.items()))


def status(output: str, storage_options: dict | None = None, cfg: RunConfig | None = None) -> dict:
    """Counts of a root: done, failed by reason, remaining (when the source is readable), rate.
    cfg: the config the root was named by (`lift3d status CONFIG`); when `lift3d run` of it would
    not continue this root, `config_mismatch` says why (the counts are the root's, not the config's)."""
    root = open_root(output, storage_options)
    run_json = read_run_json(root)
    if run_json is None:
        raise ConfigError(no_run_json(root, output))
    state = CommitLog(root).load()
    out = {
        "output": output,
        "config_hash": run_json.get("config_hash"),
        "done": len(state.done),
        "failed": len(state.failed),
        "failed_by_reason": state.reason_counts,
        "failed_by_kind": reason_kinds(state.failed.values()),
        "markers": state.n_markers,
    }
    runs = read_journal(root)
    try:
        # The source alone: a run.json written by an older lift3d may hold settings this one refuses
        # (an options key it now checks), which say nothing about how many images there are.
        conf = run_json["config"]
        # The latest run's source: a --force-config run over another manifest counted against run.json's
        # (the first run's) said "remaining 0" while that run had images left (QA).
        latest = next((r["source"] for r in reversed(runs) if isinstance(r.get("source"), dict)), None)
        counted = conf["source"] if latest is None or latest == conf["source"] else latest
        if counted is not conf["source"]:
            out["source_of"] = "latest run"
        source = TypeAdapter(Source).validate_python(counted)
        so = storage_options or conf.get("storage_options") or {}
        ids = _source_ids(source, so, conf.get("output"))
        if ids is None:  # not listed (a COCO JSON): the count, as if the source had not changed
            total = _source_total(source, so, conf.get("output"))
            out["remaining"] = max(0, total - len(state.done) - len(state.failed))
        else:
            # What the source holds now: images added since count as remaining, and images done or
            # failed that it no longer holds are counted apart (QA: "done 10, remaining 0" for a
            # folder of 9 images, 2 of them new).
            total = len(ids)
            seen = state.done | set(state.failed)
            n_seen = int(pc.sum(pc.is_in(ids, value_set=pa.array(list(seen), pa.string()))).as_py() or 0)
            out["remaining"] = total - n_seen
            if len(seen) > n_seen:
                out["not_in_source"] = len(seen) - n_seen
        out["total"] = total
    except Exception as e:
        # A source on another store than the root, unreachable or without credentials here (a root
        # copied to local disk): the counts of the root still print (QA: status ended with the
        # store's error instead). botocore's errors are no OSError.
        if not (isinstance(e, ValueError | OSError | KeyError | TypeError) or is_store_error(e)):
            raise
        out["remaining"] = None
        why = f"{type(e).__name__}: {e}" if is_store_error(e) else str(e)  # botocore's text names no type
        out["source_unreadable"] = " ".join(why.split())
    if runs:
        last = runs[-1]
        out["runs"] = len(runs)
        out["last_run"] = {
            k: last.get(k) for k in ("started_at", "ended_at", "alive_at", "outcome", "ok", "failed", "wall_s", "error")
        }
        if last.get("skipped_annotations"):
            out["last_run"]["skipped_annotations"] = last["skipped_annotations"]
        # The root's: every run's lifted scenes (a rerun with nothing to do hid them, as the block
        # lived under its last run alone, QA).
        if skipped := merged_skipped([r.get("skipped_annotations") for r in runs]):
            out["skipped_annotations"] = skipped
        out["last_run"]["config_hash"] = last.get("config_hash")
        # A run of this host whose process is gone was killed, whatever its heartbeat's age says.
        out["last_run"]["gone"] = (
            not last.get("outcome")
            and last.get("host") == platform.node()
            and isinstance(last.get("pid"), int)
            and not _pid_alive(last["pid"])
        )
        out["last_run"]["pid"] = last.get("pid")
        # Runs that may have committed scenes (a start that failed before any commit made none).
        wrote = [r for r in runs if _wrote(r)]
        hashes = Counter(r.get("config_hash") for r in wrote)
        if len(hashes) > 1:
            out["config_hashes"] = dict(hashes)  # --force-config continued it with another config
        revs = Counter(r.get("outputs_rev", 1) for r in wrote)
        if len(revs) > 1:
            out["outputs_revs"] = {int(k): n for k, n in sorted(revs.items())}  # resumed by a newer lift3d
    # The rate of the last run that had images to lift (a rerun that found nothing to do has none).
    lifting = [r for r in runs if r.get("todo") or r.get("ended_at") is None]
    rate = _run_rate(lifting[-1], state.records) if lifting else _latest_rate(state.records)
    if rate is not None:
        out["images_per_s"], out["rate_window"] = rate
    # A root no run of its config committed to is taken over by another config (plan_input): no note.
    if cfg is not None and (mismatch := config_mismatch(cfg, run_json)) and not _abandoned(root, state, run_json):
        out["config_mismatch"] = mismatch
    elif cfg is not None and state.done and (change := _categories_changed(root, cfg)):
        out["config_mismatch"] = f"{change}; --force-config continues with the new table"  # as run refuses it
    return out


def _categories_changed(root, cfg: RunConfig) -> str | None:
    """category_change of the config's source now against the root's table, where reading the source's
    table is cheap (a manifest's categories file, an index's); a COCO JSON's is inside the JSON itself,
    which `status` does not parse whole: not checked. None when unreadable (the run will say why)."""
    src = cfg.source
    try:
        if isinstance(src, ManifestSource):
            categories = manifest_categories(src, cfg.storage_options)
        elif isinstance(src, IndexSource):
            from pipeline.coco_index import read_index_categories

            categories = read_index_categories(src.path, cfg.storage_options)
        else:
            return None
        return category_change(root, categories, read_categories(root))
    except (SourceError, ValueError, OSError):
        return None


RATE_GAP_S = 600.0
"""A pause between commits longer than this separates two runs of a root (`status`'s rate)."""


def _source_ids(src, storage_options: dict | None, output: str | None = None) -> pa.Array | None:
    """The image ids a source gives now, where listing them costs what a run's plan does (an index's
    shards' id column, a folder or manifest); None for a COCO JSON (parsed whole to list its ids)."""
    if isinstance(src, CocoSource):
        return None
    if isinstance(src, IndexSource):
        from pipeline.coco_index import list_shards

        return _shard_ids(list_shards(src.path, storage_options), storage_options)
    return load_source(src, storage_options, output).table["image_id"].combine_chunks()


def _source_total(src, storage_options: dict | None, output: str | None = None) -> int:
    """How many rows the source gives, without building them where that is costly: an index's
    index.json holds the count, a COCO JSON is counted streaming (json.load of COCO-scale files
    takes GBs and a while)."""
    if isinstance(src, IndexSource):
        from pipeline.coco_index import read_index as read_coco_index

        return int(read_coco_index(src.path, storage_options)["counts"]["images"])
    if isinstance(src, CocoSource):
        from pipeline.coco_index import count_images

        try:
            return count_images(src.annotations, storage_options)
        except SourceError:  # not strict JSON (NaN, say), which json.load, as the run does, reads
            pass
    return load_source(src, storage_options, output).table.num_rows


def _ok_commit_times(table: pa.Table | None) -> np.ndarray:
    """Sorted commit times (seconds since the epoch) of the images committed ok."""
    if table is None or table.num_rows == 0 or "committed_at" not in table.column_names:
        return np.empty(0)
    ok = pc.filter(table["committed_at"], pc.equal(table["status"], "ok"))
    return np.sort(pc.cast(ok, pa.int64()).to_numpy(zero_copy_only=False)) / 1e3  # committed_at: ms


def _rate(images: int, seconds: float) -> tuple[float, dict] | None:
    if not images or seconds <= 0:
        return None
    return round(images / seconds, 2), {"images": int(images), "seconds": round(float(seconds), 1)}


def _run_rate(run: dict, table: pa.Table | None) -> tuple[float, dict] | None:
    """(images/s, window) of a journaled run: its committed images over its wall time once it has
    ended, else those committed since it started over the time to its latest commit."""
    if run.get("ended_at") is not None and run.get("wall_s"):
        return _rate(int(run.get("ok") or 0), float(run["wall_s"]))
    since = _ok_commit_times(table)
    since = since[since >= run["started_at"]]
    return _rate(since.size, float(since[-1] - run["started_at"])) if since.size else None


def _latest_rate(table: pa.Table | None) -> tuple[float, dict] | None:
    """(images/s, window) of the latest run, for roots without a journal: images committed ok after
    its first commit, over the time from that commit to the last. A pause over RATE_GAP_S starts a
    new run, so a root resumed days later reports the speed of the resumed run, not the total over
    the days between."""
    t = _ok_commit_times(table)
    if t.size < 2:
        return None
    gaps = np.flatnonzero(np.diff(t) > RATE_GAP_S)
    first = t[gaps[-1] + 1] if gaps.size else t[0]
    # the images the first commit lists were lifted before the window opened
    return _rate(int(np.sum(t > first)), float(t[-1] - first))


__all__ = ["run", "status", "RunSummary"]
