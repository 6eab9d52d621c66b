"""The commit log: which images of a run are done, which failed and why.

A write task first writes its scenes and index part, then, LAST, one marker
``_commits/<key>.parquet`` listing every image id of its batch with ``status`` ``ok`` or
``failed``, a ``reason`` for failures and the ``attempts`` count. The marker is created only if
absent (:meth:`pipeline.storage.Root.write_if_absent`), and ``key`` is a function of the batch's
ids (:func:`batch_key`), so a retried task aims at the same marker and cannot commit twice.

An image counts as done exactly when some marker lists it as ``ok``. A kill before the marker
leaves scene files that the rerun overwrites (same deterministic paths); a kill after it leaves
nothing to redo. On start the runner calls :meth:`CommitLog.load` and drops
``state.ids_to_skip(retry_failed)`` from its input before any model runs.

Each marker row also carries its task's ``key`` and ``committed_at``, so that
:meth:`CommitLog.compact` can fold thousands of small markers into one file without losing
which tasks committed (the index reader keeps only committed index parts).
"""

from __future__ import annotations

import hashlib
import io
import re
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from pipeline.storage import Root, open_root

__all__ = [
    "COMMITS_DIR",
    "MARKER_SCHEMA",
    "STATUSES",
    "CommitLog",
    "CommitState",
    "batch_key",
    "check_key",
    "bench_load",
]

COMMITS_DIR = "_commits"
STATUSES = ("ok", "failed")
MARKER_SCHEMA = pa.schema(
    [
        pa.field("image_id", pa.string(), nullable=False),
        pa.field("key", pa.string(), nullable=False),
        pa.field("status", pa.string(), nullable=False),
        pa.field("reason", pa.string()),
        pa.field("attempts", pa.int32(), nullable=False),
        pa.field("committed_at", pa.timestamp("ms", tz="UTC"), nullable=False),
    ]
)
COMPACTED_PREFIX = "compacted-"
WRITER_KEY = b"lift3d_writer"
_KEY = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_key(key: str) -> str:
    """Return ``key`` if it is a safe marker/part name (``[A-Za-z0-9][A-Za-z0-9._-]{0,127}``)."""
    if not isinstance(key, str) or not _KEY.fullmatch(key):
        raise ValueError(f"commit key must match [A-Za-z0-9][A-Za-z0-9._-]{{0,127}}, got {key!r}")
    return key


def batch_key(image_ids: Iterable[str], attempt: int = 1) -> str:
    """Deterministic key of a write task: sha1 (40 hex) of its sorted, distinct image ids.

    The same batch always maps to the same marker, so a retried Ray task cannot commit twice.
    ``attempt`` is the pipeline-level attempt of the batch (1 for a first run; previous
    attempts + 1 when failed images are retried on request): it is mixed into the key for
    attempt > 1, because a retry batch holding exactly the ids of an earlier all-failed batch
    would otherwise find that batch's marker and be unable to record its new outcome.
    """
    if not isinstance(attempt, int) or attempt < 1:
        raise ValueError(f"attempt must be an int >= 1, got {attempt!r}")
    ids = set(image_ids)
    if not ids:
        raise ValueError("batch_key needs at least one image id")
    if not all(isinstance(i, str) for i in ids):
        kinds = sorted({type(i).__name__ for i in ids if not isinstance(i, str)})
        raise ValueError(f"image ids must be str, got {kinds}")
    h = hashlib.sha1()
    for image_id in sorted(ids):
        raw = image_id.encode("utf-8", "surrogatepass")
        # Length-prefixed, so no choice of separator characters inside ids can alias two batches.
        h.update(len(raw).to_bytes(8, "little"))
        h.update(raw)
    if attempt != 1:
        h.update(b"\x00attempt=" + str(attempt).encode())
    return h.hexdigest()


@dataclass
class CommitState:
    """What the markers of a root say, with ok winning over failed for the same id.

    ``done``: ids some marker lists as ok. ``failed``: id -> reason of its latest failed record,
    for ids never committed ok. ``reason_counts``: how many failed ids have each reason.
    ``attempts`` (computed on first use): id -> the highest attempt count recorded for it.
    ``markers``: the root-relative paths of the marker files read.
    """

    done: set[str] = field(default_factory=set)
    failed: dict[str, str] = field(default_factory=dict)
    markers: frozenset[str] = frozenset()
    _table: pa.Table | None = field(default=None, repr=False)

    @property
    def n_markers(self) -> int:
        return len(self.markers)

    @property
    def records(self) -> pa.Table | None:
        """Every marker row read (image_id, status, reason, attempts, committed_at), unordered."""
        return self._table

    @property
    def reason_counts(self) -> dict[str, int]:
        """Failed ids per exact reason, most common first."""
        return dict(Counter(self.failed.values()).most_common())

    @cached_property
    def attempts(self) -> dict[str, int]:
        """id -> highest ``attempts`` over all its records (the latest attempt has the highest)."""
        if self._table is None or self._table.num_rows == 0:
            return {}
        grouped = self._table.group_by("image_id").aggregate([("attempts", "max")])
        ids = grouped.column("image_id").to_pylist()
        return dict(zip(ids, grouped.column("attempts_max").to_pylist(), strict=True))

    def status_of(self, image_id: str) -> str | None:
        """'ok', 'failed' or None (never committed)."""
        if image_id in self.done:
            return "ok"
        return "failed" if image_id in self.failed else None

    def ids_to_skip(self, retry_failed: bool) -> set[str]:
        """Ids a resumed run removes from its input: done ones, plus failed ones unless retried.

        A new set each call, so callers may change it without touching the state.
        """
        if retry_failed:
            return set(self.done)
        return self.done | self.failed.keys()


class CommitLog:
    """The ``_commits/`` folder of an output root (local path, URL or :class:`Root`).

    Markers are small (one write task each), so a long run leaves many of them: 2 M images in
    tasks of 16 make 125 000 files, slow to list and read (about 0.4 ms each locally, one GET
    each on S3). :meth:`compact` folds them into one file; run it from one process (the
    driver, at start or end of a run), never from write tasks.
    """

    def __init__(self, root: Root | str, storage_options: Mapping[str, Any] | None = None) -> None:
        self.root = open_root(root, storage_options)

    @staticmethod
    def marker_path(key: str) -> str:
        """Root-relative path of the marker of ``key``."""
        return f"{COMMITS_DIR}/{check_key(key)}.parquet"

    def keys(self) -> list[str]:
        """Names (file stems) of the marker files present, sorted; compacted files included.

        For "which tasks committed", use :meth:`committed_keys`, which also sees through
        compaction.
        """
        return [p[len(COMMITS_DIR) + 1 : -len(".parquet")] for p in self.marker_files()]

    def marker_files(self) -> list[str]:
        """Root-relative paths of the marker files present (compacted ones included), sorted."""
        # Temp files of an interrupted local write are hidden (".name.tmp") and not markers.
        return [
            p
            for p in self.root.list(COMMITS_DIR)
            if p.endswith(".parquet") and not p[len(COMMITS_DIR) + 1 :].startswith(".")
        ]

    # ----------------------------------------------------------------------------- write
    def commit(self, key: str, records: Sequence[Mapping[str, Any]], writer: str | None = None) -> bool:
        """Write the marker of ``key`` listing ``records``; False if the marker already existed.

        Each record: ``image_id`` (str), ``status`` ('ok'|'failed'), ``reason`` (str, required
        for failed; default None), ``attempts`` (int >= 1; default 1). Call this after the
        batch's scenes and index part are written. An existing marker is left as it is: the
        first commit of a key wins, which is what makes a retried task harmless. (After
        :meth:`compact` removed a marker, a late retry of its task writes a second one; the ids
        then appear twice, which :meth:`load` resolves: ok wins, else the latest failure.)
        """
        for i, rec in enumerate(records):
            if not isinstance(rec, Mapping):
                raise ValueError(f"record {i} is a {type(rec).__name__}, expected a dict")
            missing = {"image_id", "status"} - rec.keys()
            if missing:
                raise ValueError(f"record {i} lacks {sorted(missing)}")
        try:
            table = pa.table(
                {
                    "image_id": pa.array([r["image_id"] for r in records], pa.string()),
                    "status": pa.array([r["status"] for r in records], pa.string()),
                    "reason": pa.array([r.get("reason") for r in records], pa.string()),
                    "attempts": pa.array([r.get("attempts", 1) for r in records], pa.int32()),
                }
            )
        except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
            raise ValueError(f"commit records of {key!r} have a wrongly typed field: {exc}") from exc
        return self.commit_table(key, table, writer)

    def commit_table(self, key: str, table: pa.Table, writer: str | None = None) -> bool:
        """Columnar :meth:`commit`: ``table`` has image_id, status, reason, attempts columns.
        writer: who commits (a run's id), kept in the marker's metadata (:meth:`writer_of`)."""
        path = self.marker_path(key)
        if key.startswith(COMPACTED_PREFIX):
            raise ValueError(f"commit key {key!r} uses the prefix reserved for compacted markers")
        table = _validated_marker(table, key)
        if writer:
            table = table.replace_schema_metadata({**(table.schema.metadata or {}), WRITER_KEY: writer.encode()})
        return self.root.write_if_absent(path, _parquet_bytes(table))

    def writer_of(self, marker: str) -> str | None:
        """The writer a marker names (None for markers written without one, or by older versions)."""
        meta = pq.read_schema(io.BytesIO(self.root.read_bytes(marker))).metadata or {}
        return meta[WRITER_KEY].decode() if WRITER_KEY in meta else None

    # ----------------------------------------------------------------------------- read
    def read_table(self, columns: Sequence[str] | None = None, paths: Sequence[str] | None = None) -> pa.Table:
        """All markers' records as one table (MARKER_SCHEMA, or ``columns`` of it), unordered.

        ``paths`` restricts the read to those marker files (default: all present). A marker that
        vanishes mid-read (a concurrent :meth:`compact`) raises ``FileNotFoundError``; any other
        unreadable marker raises ``ValueError`` naming it.
        """
        paths = self.marker_files() if paths is None else list(paths)
        schema = MARKER_SCHEMA if columns is None else pa.schema([MARKER_SCHEMA.field(c) for c in columns])
        if not paths:
            return schema.empty_table()
        if self.root.is_local:
            # Arrow's own reader: multi-threaded, no Python per file beyond the listing.
            try:
                ds = pads.dataset([self.root.path(p) for p in paths], schema=MARKER_SCHEMA, format="parquet")
                return ds.to_table(columns=schema.names)
            except FileNotFoundError:
                raise
            except (pa.ArrowInvalid, OSError) as exc:
                raise ValueError(self._unreadable(self._first_unreadable(paths), exc)) from exc
        blobs = self.root.read_many(paths)
        tables = []
        for p in paths:
            try:
                t = pq.read_table(pa.BufferReader(blobs[p]), schema=MARKER_SCHEMA, columns=schema.names)
            except (pa.ArrowInvalid, OSError) as exc:
                raise ValueError(self._unreadable(p, exc)) from exc
            tables.append(t)
        return pa.concat_tables(tables)

    def _first_unreadable(self, paths: list[str]) -> str | None:
        """The first of a local root's marker files Arrow cannot read (its dataset reader names none)."""
        for p in paths:
            try:
                pq.read_table(self.root.path(p), schema=MARKER_SCHEMA)
            except (pa.ArrowInvalid, OSError):
                return p
        return None

    def _unreadable(self, path: str | None, exc: BaseException) -> str:
        """What to do about an unreadable marker (damaged on disk or in the store: a marker is written
        atomically, so no crash of ours leaves one): every command that loads the log stops on it."""
        where = self.root.path(path) if path else f"a commit marker under {self.root.path(COMMITS_DIR)}"
        return (
            f"{where} is unreadable ({exc}). Restore it from a backup, or move it out of {COMMITS_DIR}/: the "
            "images it recorded then count as not done, and the next run lifts them again (their scenes are "
            "rewritten in place)"
        )

    def _read_consistent(self, columns: Sequence[str] | None = None) -> tuple[pa.Table, list[str]]:
        # A compaction between our listing and our reads removes files we listed; its output
        # holds their rows, so listing again gives a complete view.
        for _ in range(5):
            paths = self.marker_files()
            try:
                return self.read_table(columns, paths), paths
            except FileNotFoundError:
                continue
        where = self.root.path(COMMITS_DIR)
        raise RuntimeError(f"markers under {where} keep vanishing: is a compaction running in a loop?")

    def committed_keys(self) -> set[str]:
        """Keys of every committed write task, also those folded into compacted markers."""
        table, _ = self._read_consistent(["key"])
        return set(pc.unique(table["key"]).to_pylist()) if table.num_rows else set()

    def keys_and_done(self) -> tuple[set[str], pa.Array]:
        """(committed_keys, the ids lifted ok in any marker as a unique string array): what read_index
        keeps index parts and rows by, from one read of the markers."""
        table, _ = self._read_consistent(["key", "image_id", "status"])
        if not table.num_rows:
            return set(), pa.array([], pa.string())
        ok = table.filter(pc.equal(table["status"], "ok"))["image_id"]
        return set(pc.unique(table["key"]).to_pylist()), pc.unique(ok.combine_chunks())

    def load(self) -> CommitState:
        """Read every marker and resolve each id: ok anywhere wins; else its latest failure."""
        table, paths = self._read_consistent(["image_id", "status", "reason", "attempts", "committed_at"])
        if table.num_rows == 0:
            return CommitState(markers=frozenset(paths), _table=table)
        statuses = set(pc.unique(table["status"]).to_pylist())
        unknown = statuses - set(STATUSES)
        if unknown:
            where = self.root.path(COMMITS_DIR)
            raise ValueError(f"commit markers under {where} hold unknown statuses {sorted(unknown)}")
        is_ok = pc.equal(table["status"], "ok")
        # A Python set dedupes as fast as pc.unique would, and the set is what callers need.
        done = set(pc.filter(table["image_id"], is_ok).to_pylist())
        failed: dict[str, str] = {}
        if "failed" in statuses:
            bad = table.filter(pc.invert(is_ok)).select(["image_id", "reason", "attempts", "committed_at"])
            # Sorted oldest first, so the latest failure (most attempts, then latest commit) wins.
            bad = bad.sort_by([("attempts", "ascending"), ("committed_at", "ascending")])
            ids, reasons = bad["image_id"].to_pylist(), bad["reason"].to_pylist()
            failed = {i: r for i, r in zip(ids, reasons, strict=True) if i not in done}
        return CommitState(done=done, failed=failed, markers=frozenset(paths), _table=table)

    # ----------------------------------------------------------------------------- compact
    def compact(self, min_files: int = 2) -> dict[str, Any]:
        """Fold all marker files into one ``_commits/compacted-<hash>.parquet``; return counts.

        Safe at any kill point: the compacted file (every row of every input, keys included) is
        written atomically before any input is removed, and duplicate rows are harmless to
        :meth:`load`. Does nothing with fewer than ``min_files`` files. One process at a time.
        """
        paths = self.marker_files()
        if len(paths) < max(2, min_files):
            return {"files_in": len(paths), "rows": None, "compacted": None}
        table = self.read_table(paths=paths)
        digest = hashlib.sha1("\n".join(paths).encode("utf-8")).hexdigest()
        out = f"{COMMITS_DIR}/{COMPACTED_PREFIX}{digest}.parquet"
        self.root.write_bytes_atomic(out, _parquet_bytes(table, row_group_size=262_144))
        self.root.remove_many([p for p in paths if p != out])
        return {"files_in": len(paths), "rows": table.num_rows, "compacted": out}


def _parquet_bytes(table: pa.Table, row_group_size: int | None = None) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", row_group_size=row_group_size)
    return buf.getvalue()


def _validated_marker(table: pa.Table, key: str) -> pa.Table:
    need = ("image_id", "status", "reason", "attempts")
    missing = [c for c in need if c not in table.column_names]
    if missing:
        raise ValueError(f"commit {key!r}: table lacks columns {missing}")
    n = table.num_rows
    if n == 0:
        raise ValueError(f"commit {key!r} has no records; a marker must list its batch's ids")
    try:
        ids = table["image_id"].cast(pa.string())
        status = table["status"].cast(pa.string())
        reason = table["reason"].cast(pa.string())
        attempts = table["attempts"].cast(pa.int32())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise ValueError(f"commit {key!r}: wrongly typed column: {exc}") from exc
    if ids.null_count or pc.any(pc.equal(pc.utf8_length(ids), 0)).as_py():
        raise ValueError(f"commit {key!r}: image_id must be non-empty strings")
    if pc.count_distinct(ids).as_py() != n:
        raise ValueError(f"commit {key!r}: duplicate image ids in one batch")
    if status.null_count or not pc.all(pc.is_in(status, value_set=pa.array(STATUSES))).as_py():
        raise ValueError(f"commit {key!r}: status must be one of {STATUSES}")
    no_reason = pc.or_kleene(pc.is_null(reason), pc.equal(pc.utf8_length(reason), 0))
    if pc.any(pc.and_(pc.equal(status, "failed"), pc.fill_null(no_reason, True))).as_py():
        raise ValueError(f"commit {key!r}: a failed record needs a non-empty reason")
    if attempts.null_count or pc.any(pc.less(attempts, 1)).as_py():
        raise ValueError(f"commit {key!r}: attempts must be integers >= 1")
    now = pa.scalar(int(time.time() * 1000), pa.timestamp("ms", tz="UTC"))
    columns = [ids, pa.repeat(pa.scalar(key), n), status, reason, attempts, pa.repeat(now, n)]
    return pa.table(columns, schema=MARKER_SCHEMA)


def bench_load(
    n_ids: int,
    n_markers: int = 200,
    root: Root | str | None = None,
    fail_every: int = 100,
    compact: bool = False,
) -> dict[str, Any]:
    """Write ``n_ids`` ids over ``n_markers`` markers, then time :meth:`CommitLog.load`.

    Every ``fail_every``-th id is committed as failed so the failure path is timed too. With
    ``compact``, the markers are then compacted and the load is timed again. With no ``root``
    a temporary local folder is used and removed. Returns n_ids, n_markers, write_s, load_s,
    ids_per_s (and compact_s, load_compacted_s), for the benchmark script. Raises
    ``RuntimeError`` when the loaded state does not match what was written.
    """
    if n_ids < n_markers or n_markers < 1:
        raise ValueError("need n_ids >= n_markers >= 1")
    tmp = tempfile.mkdtemp(prefix="lift3d-bench-commits-") if root is None else None
    try:
        log = CommitLog(tmp if root is None else root)
        t0 = time.perf_counter()
        per = -(-n_ids // n_markers)
        written = 0
        for m in range(n_markers):
            lo, hi = m * per, min(n_ids, (m + 1) * per)
            if lo >= hi:
                break
            ids = pa.array([f"bench/{i:012d}.jpg" for i in range(lo, hi)], pa.string())
            failed = pa.array([i % fail_every == 0 for i in range(lo, hi)])
            table = pa.table(
                {
                    "image_id": ids,
                    "status": pc.if_else(failed, "failed", "ok"),
                    "reason": pc.if_else(failed, "bench: synthetic failure", pa.scalar(None, pa.string())),
                    "attempts": pa.array([1] * (hi - lo), pa.int32()),
                }
            )
            log.commit_table(f"bench-{m:06d}", table)
            written += 1
        out: dict[str, Any] = {"n_ids": n_ids, "n_markers": written}
        out["write_s"] = round(time.perf_counter() - t0, 3)

        def timed_load() -> float:
            t = time.perf_counter()
            state = log.load()
            elapsed = time.perf_counter() - t
            n_failed = -(-n_ids // fail_every)
            if len(state.done) != n_ids - n_failed or len(state.failed) != n_failed:
                raise RuntimeError(
                    f"bench_load: loaded {len(state.done)} ok + {len(state.failed)} failed, "
                    f"wrote {n_ids - n_failed} + {n_failed}"
                )
            return elapsed

        load_s = timed_load()
        out["load_s"] = round(load_s, 3)
        out["ids_per_s"] = round(n_ids / load_s) if load_s > 0 else None
        if compact:
            t0 = time.perf_counter()
            log.compact()
            out["compact_s"] = round(time.perf_counter() - t0, 3)
            out["load_compacted_s"] = round(timed_load(), 3)
        return out
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
