"""`lift3d index`: a huge COCO / Objects365 instances JSON → Parquet shards, in bounded memory.

``json.load`` of Objects365 train (~1.7 M images, ~25 M boxes, several GB of JSON) needs tens of GB
of RAM on one machine, so million-scale runs read an index built once by :func:`build_index`::

    out/shard-00000.parquet …  ROW_SCHEMA rows (pipeline.sources), one per image
    out/categories.json        the JSON's `categories` (the dicts that have an `id`)
    out/index.json             counts, the shard list, the source's fingerprint; written last = done

The rows are the ones :func:`pipeline.sources.coco_rows` makes from the same JSON: same image ids
and uris, the same error rules (hostile or missing file_name, a repeated id becomes
``<dataset>/<id>#dup<row>``), each image's annotations in file order. Shard ``k`` holds the images
at rows ``[k·shard_images, (k+1)·shard_images)`` of the JSON's `images` list, ordered by image id
(numerically for integer ids) within the shard.

How memory stays bounded:

- One streaming parse (ijson, C backend) yields images, annotations and categories in file order
  (:class:`_Prefixes`), whatever the order of the top-level keys.
- Per image only its id and row number stay in memory (16 bytes for an integer id); the rest of
  the image record goes to a spill file on local temp disk as it is read.
- Each annotation is serialised as it is read and appended to its shard's spill file (Arrow IPC);
  its image is found by a vectorised search over the sorted ids. When the JSON puts annotations
  before images, they are spilled as they come and routed once the images are known (a pass over
  the local spill, not a second parse of the JSON).
- Each shard is assembled from its own spill: peak memory ≈ one shard's annotation JSON (about
  ``shard_images × boxes per image × ~180 bytes`` for Objects365) plus the id table.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import io
import json
import os
import re
import sys
import tempfile
import time
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.sources import ROW_SCHEMA, SourceError, SourceRows, _dataset_name, _escapes, _join
from pipeline.storage import open_root

__all__ = ["INDEX_FORMAT", "build_index", "index_rows", "list_shards", "read_index", "source_fingerprint"]

INDEX_FORMAT = "lift3d.coco_index"
INDEX_VERSION = 1

_IMAGES, _ANNS, _CATS = "images.item", "annotations.item", "categories.item"
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1
_READ_SIZE = 256 << 10  # ijson builds every item of one read before yielding any
_IMAGE_BATCH = 16_384  # image records per spill batch
_ANN_BATCH = 8192  # annotations serialised between two routing steps
_ROW_GROUP = 8_192  # rows per Parquet row group (the unit a reader can split a shard into)
_MAX_OPEN_SPILLS = 128  # open spill files at once; shards beyond that share a spill
_PROGRESS_EVERY_S = 10.0

_IMAGE_SPILL = pa.schema(
    [
        ("id_text", pa.string()),  # f"{id}": what the row's image_id is made of
        ("id_repr", pa.string()),  # repr(id): what the duplicate-id message quotes
        ("id_int", pa.int64()),  # the id when it is an integer (null otherwise): the sort key
        ("uri", pa.string()),
        ("error", pa.string()),
        ("meta", pa.string()),
    ]
)
_ANN_SPILL = pa.schema([("gid", pa.int64()), ("ann", pa.string())])
# Annotations read before any image: their image id as int64, or as JSON when it is not one.
_PENDING_SPILL = pa.schema([("id_int", pa.int64()), ("id_json", pa.string()), ("ann", pa.string())])
_SPILL_OPTIONS = pa.ipc.IpcWriteOptions(compression="lz4")
_CANONICAL_INT = re.compile(r"-?(0|[1-9][0-9]*)")


# ----------------------------------------------------------------------------- public API
def build_index(
    annotations: str,
    images_root: str,
    out: str,
    dataset: str | None = None,
    shard_images: int = 100_000,
    storage_options: dict | None = None,
    progress: bool = True,
    tmp_dir: str | None = None,
) -> dict:
    """Convert a COCO instances JSON into Parquet shards under ``out``; return what index.json says.

    ``annotations``: path/URL of the JSON (read once, streamed). ``images_root``: the folder/URL
    its ``file_name`` entries are relative to (becomes each row's ``uri``). ``out``: local folder
    or fsspec URL; every file is written atomically, ``index.json`` last, and a rebuild removes
    shards the new index no longer lists. ``dataset``: image-id prefix (default: the JSON's
    stem). ``shard_images``: images per shard; peak memory grows with it (see the module doc).
    ``storage_options`` apply to both the JSON and ``out``. ``tmp_dir``: local folder for the
    spill files (default: the system temp dir; needs about the JSON's size, lz4-compressed).

    Raises :class:`pipeline.sources.SourceError` when the JSON is missing, not valid JSON, or has
    no ``images`` list, and ``ValueError`` for a bad ``shard_images``.
    """
    if not isinstance(shard_images, int) or isinstance(shard_images, bool) or shard_images < 1:
        raise ValueError(f"shard_images must be a positive integer, got {shard_images!r}")
    ijson = _require_ijson()
    opts = dict(storage_options or {})
    ds = _dataset_name(dataset, annotations)
    fingerprint = source_fingerprint(annotations, opts)
    root = open_root(out, opts)
    # A rebuild must never leave an old index.json describing a half-written set of shards.
    root.remove_many(["index.json"])
    meter = _Progress(enabled=progress, total_bytes=fingerprint["size"])

    with tempfile.TemporaryDirectory(prefix="lift3d-index-", dir=tmp_dir) as spill_dir:
        images = _ImageTable(os.path.join(spill_dir, "images.arrow"), ds, images_root)
        router: _AnnRouter | None = None
        pending = _PendingSpill(os.path.join(spill_dir, "pending.arrow"))
        categories: list[dict] = []
        raw_image_items = 0
        batch_ids: list = []
        batch_json: list[str] = []
        n_annotations = 0
        dumps = json.dumps

        def flush() -> None:
            if not batch_json:
                return
            if router is not None:
                router.route(batch_ids, batch_json)
            else:
                pending.write(batch_ids, batch_json)
            batch_ids.clear()
            batch_json.clear()

        try:
            for tag, item in _tagged_items(annotations, opts, meter):
                if tag == _ANNS:
                    if type(item) is not dict:
                        continue
                    if router is None and images.n_rows:
                        # Annotations after images: the images array is complete (arrays are
                        # contiguous), so ids can be resolved from here on, without a spill pass.
                        router = _AnnRouter(images.finish(shard_images), spill_dir)
                    batch_ids.append(item.get("image_id"))
                    batch_json.append(dumps(item))
                    n_annotations += 1
                    if len(batch_json) >= _ANN_BATCH:
                        flush()
                        meter.tick(images.n_rows, n_annotations)
                elif tag == _IMAGES:
                    raw_image_items += 1
                    if router is not None:
                        raise SourceError(
                            "source.annotations: images appear again after the annotations — the JSON "
                            "has more than one top-level `images` key"
                        )
                    images.add(item)
                    if images.n_rows % _IMAGE_BATCH == 0:
                        meter.tick(images.n_rows, n_annotations)
                elif isinstance(item, dict) and "id" in item:
                    categories.append(item)
            flush()
        except FileNotFoundError:
            raise SourceError(f"source.annotations: file not found: {annotations}") from None
        except ijson.JSONError as e:
            raise SourceError(f"source.annotations: not valid JSON ({e})") from None

        if raw_image_items == 0 and not _has_images_list(annotations, opts):
            raise SourceError("source.annotations: a COCO JSON needs an `images` list")
        if router is None:
            router = _AnnRouter(images.finish(shard_images), spill_dir)
            for ids, jsons in pending.read():
                router.route(ids, jsons)
        router.close()
        meter.tick(images.n_rows, n_annotations, force=True)

        shard_entries, error_rows = _write_shards(root, images, router, ds, meter)

    shard_names = {s["path"] for s in shard_entries}
    root.remove_many([p for p in root.glob("shard-*.parquet") if p not in shard_names])
    root.write_bytes_atomic("categories.json", json.dumps(categories).encode())
    index = {
        "format": INDEX_FORMAT,
        "version": INDEX_VERSION,
        "dataset": ds,
        "images_root": images_root,
        "shard_images": shard_images,
        "source": fingerprint,
        "counts": {
            "images": images.n_rows,
            "annotations": n_annotations,
            "orphan_annotations": router.orphans,
            "error_rows": error_rows,
            "duplicate_ids": len(images.ids.dup_rows),
            "categories": len(categories),
            "shards": len(shard_entries),
        },
        "shards": shard_entries,
    }
    root.write_bytes_atomic("index.json", json.dumps(index, indent=1).encode())
    meter.done(index)
    return index


def read_index(index_dir: str, storage_options: dict | None = None) -> dict:
    """The ``index.json`` of a finished index; :class:`SourceError` if there is none or it is foreign."""
    root = open_root(index_dir, storage_options)
    try:
        index = json.loads(root.read_bytes("index.json"))
    except FileNotFoundError:
        raise SourceError(
            f"{index_dir}: no index.json — not a finished `lift3d index` output (build it, or rebuild "
            "it if a build was interrupted)"
        ) from None
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        raise SourceError(f"{index_dir}/index.json is not a lift3d COCO index")
    if index.get("version") != INDEX_VERSION:
        raise SourceError(
            f"{index_dir}: index version {index.get('version')!r}, this lift3d reads version {INDEX_VERSION}; "
            "rebuild it with `lift3d index`"
        )
    return index


def list_shards(index_dir: str, storage_options: dict | None = None) -> list[str]:
    """The index's shard files in order: absolute local paths, or fsspec URLs for remote roots."""
    root = open_root(index_dir, storage_options)
    index = read_index(index_dir, storage_options)
    paths = [root.path(s["path"]) for s in index["shards"]]
    return paths if root.is_local else [root.fs.unstrip_protocol(p) for p in paths]


def index_rows(index_dir: str, storage_options: dict | None = None) -> SourceRows:
    """All rows of an index as one table (ROW_SCHEMA) plus its categories, like ``coco_rows``.

    Loads every shard into memory: fine for checks and small sets; million-image runs read
    :func:`list_shards` in parallel instead. ``orphan_annotations`` is set as ``coco_rows`` sets it.
    """
    root = open_root(index_dir, storage_options)
    index = read_index(index_dir, storage_options)
    tables = []
    for s in index["shards"]:
        t = pq.read_table(io.BytesIO(root.read_bytes(s["path"])))
        if not t.schema.equals(ROW_SCHEMA):
            raise SourceError(f"{index_dir}/{s['path']}: columns {t.schema.names} are not the row schema")
        tables.append(t)
    table = pa.concat_tables(tables) if tables else ROW_SCHEMA.empty_table()
    categories = json.loads(root.read_bytes("categories.json"))
    rows = SourceRows(table, categories)
    rows.orphan_annotations = index["counts"]["orphan_annotations"]  # type: ignore[attr-defined]
    return rows


def source_fingerprint(path: str, storage_options: dict | None = None) -> dict:
    """``{"path", "size", "mtime", "sha256"}`` of a source file; sha256 is over ``"<size>:<mtime>"``.

    Cheap (one stat) and changes whenever the file is rewritten, so a run can tell that an index
    was built from another version of the JSON. :class:`SourceError` when the file is missing.
    """
    fs, fs_path = fsspec.core.url_to_fs(path, **(storage_options or {}))
    try:
        info = fs.info(fs_path)
    except FileNotFoundError:
        raise SourceError(f"source.annotations: file not found: {path}") from None
    if info.get("type") == "directory":
        raise SourceError(f"source.annotations: {path} is a folder, not a COCO JSON")
    mtime = next((info[k] for k in ("mtime", "LastModified", "last_modified", "created") if info.get(k)), "")
    mtime = mtime.isoformat() if hasattr(mtime, "isoformat") else str(mtime)
    size = int(info.get("size") or 0)
    digest = hashlib.sha256(f"{size}:{mtime}".encode()).hexdigest()
    return {"path": path, "size": size, "mtime": mtime, "sha256": digest}


# ----------------------------------------------------------------------------- parsing
class _Prefixes:
    """An ijson prefix that matches several paths and records, in order, which one matched.

    ijson decides whether an event starts an item with ``path == prefix`` (the C backend through
    PyObject_RichCompareBool, the Python one with ``==``). ``str.__eq__`` declines a non-str, so
    Python asks this object, which answers for all of ``paths``: one parse then yields the items
    of all three top-level arrays, in file order. Each True answer starts exactly one item and no
    comparison is made while an item is being built, so ``tags[i]`` names item ``i``.
    """

    __hash__ = None  # type: ignore[assignment]

    def __init__(self, paths: tuple[str, ...]):
        self.paths = frozenset(paths)
        self.tags: collections.deque[str] = collections.deque()

    def __eq__(self, other: object) -> bool:
        if other in self.paths:
            self.tags.append(other)  # type: ignore[arg-type]
            return True
        return False


@functools.cache
def _multi_prefix_works() -> bool:
    """Whether the installed ijson honours :class:`_Prefixes` (checked on a tiny document)."""
    import ijson

    doc = b'{"annotations": [{"image_id": 1}, 2], "x": {"images": 0}, "images": [{"id": 1}], "categories": [3]}'
    try:
        m = _Prefixes((_IMAGES, _ANNS, _CATS))
        got = [(m.tags.popleft(), item) for item in ijson.items(io.BytesIO(doc), m)]
    except (TypeError, IndexError, ijson.JSONError):
        return False
    want = [(_ANNS, {"image_id": 1}), (_ANNS, 2), (_IMAGES, {"id": 1}), (_CATS, 3)]
    return got == want and not m.tags


def _require_ijson():
    try:
        import ijson
    except ImportError:
        raise ImportError("`lift3d index` streams the JSON with ijson: pip install 'ijson>=3.2'") from None
    return ijson


def _tagged_items(path: str, opts: dict, meter: _Progress) -> Iterator[tuple[str, object]]:
    """``(tag, item)`` for every element of the top-level images/annotations/categories arrays.

    One parse in file order; on an ijson that does not honour :class:`_Prefixes` (a future
    version), one parse per array instead, images first.
    """
    import ijson

    if _multi_prefix_works():
        prefixes = _Prefixes((_IMAGES, _ANNS, _CATS))
        pop = prefixes.tags.popleft
        with fsspec.open(path, "rb", **opts) as f:
            for item in ijson.items(_CountingReader(f, meter), prefixes, use_float=True, buf_size=_READ_SIZE):
                yield pop(), item
        return
    print("lift3d index: this ijson cannot match several prefixes; parsing the JSON once per array", file=sys.stderr)
    for tag in (_IMAGES, _ANNS, _CATS):
        with fsspec.open(path, "rb", **opts) as f:
            for item in ijson.items(_CountingReader(f, meter), tag, use_float=True, buf_size=_READ_SIZE):
                yield tag, item


def _has_images_list(path: str, opts: dict) -> bool:
    """Whether the JSON is an object whose (last) ``images`` member is an array (empty here)."""
    import ijson

    found = False
    with fsspec.open(path, "rb", **opts) as f:
        events = ijson.parse(f, buf_size=_READ_SIZE)
        first = next(events, None)
        if first is None or first[1] != "start_map":
            return False
        for prefix, event, value in events:
            if prefix == "" and event == "map_key" and value == "images":
                found = next(events)[1] == "start_array"
    return found


class _CountingReader:
    """A file wrapper that reports bytes read to the progress meter."""

    def __init__(self, f, meter: _Progress):
        self._f = f
        self._meter = meter

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self._meter.bytes_read += len(data)
        return data


# ----------------------------------------------------------------------------- images and ids
@dataclass
class _IdTable:
    """Image ids resolved to groups: ``gid`` = the row of the first image with that id (value equality).

    Rows that share an id (duplicates; 1 and 1.0) share a gid and all get its annotations, as in
    ``coco_rows``. Integer ids live in sorted numpy arrays; other ids in a dict.
    """

    n_rows: int
    shard_images: int
    uniq_ids: np.ndarray  # (U,) int64, sorted
    uniq_gid: np.ndarray  # (U,) int64
    other_gid: dict  # non-int64 id -> gid
    row_gid: np.ndarray  # (n_rows,) int64: each row's gid (-1: its id cannot be looked up)
    dup_rows: set[int]  # rows whose image_id becomes "#dup<row>" (same str(id) as an earlier row)
    extra_shards: dict[int, set[int]] = field(default_factory=dict)  # gid -> shards other than gid's own

    @property
    def n_shards(self) -> int:
        return -(-self.n_rows // self.shard_images)

    def lookup(self, values: list) -> np.ndarray:
        """(N,) int64 gids of annotation ``image_id`` values; -1 for an id no image has."""
        n = len(values)
        if n and all(type(v) is int for v in values):  # the common case: one vectorised search
            try:
                gids = self._lookup_ints(np.array(values, dtype=np.int64))
            except OverflowError:
                gids = None
            if gids is not None:
                if self.other_gid:  # e.g. an image id 1.0 matches annotation image_id 1, as in a dict
                    for i in np.flatnonzero(gids < 0).tolist():
                        gids[i] = self._lookup_other(values[i])
                return gids
        gids = np.full(n, -1, dtype=np.int64)
        at = [i for i, v in enumerate(values) if type(v) is int and _I64_MIN <= v <= _I64_MAX]
        if at:
            gids[at] = self._lookup_ints(np.array([values[i] for i in at], dtype=np.int64))
        for i in np.flatnonzero(gids < 0).tolist():
            gids[i] = self._lookup_other(values[i])
        return gids

    def _lookup_ints(self, ids: np.ndarray) -> np.ndarray:
        if not len(self.uniq_ids):
            return np.full(len(ids), -1, dtype=np.int64)
        at = np.minimum(np.searchsorted(self.uniq_ids, ids), len(self.uniq_ids) - 1)
        return np.where(self.uniq_ids[at] == ids, self.uniq_gid[at], -1)

    def _lookup_other(self, v) -> int:
        """gid of a non-int64 id (Python equality, as the dict in coco_rows), or -1."""
        try:
            g = self.other_gid.get(v)
        except TypeError:  # unhashable (a list as image_id): matches nothing
            return -1
        if g is not None:
            return g
        if isinstance(v, bool) or (isinstance(v, float) and v.is_integer()):
            v = int(v)  # True == 1.0 == 1
        if type(v) is int and _I64_MIN <= v <= _I64_MAX:
            return int(self._lookup_ints(np.array([v], dtype=np.int64))[0])
        return -1


class _ImageTable:
    """Collects image rows in file order: ids in memory, the rest of each record spilled to disk."""

    def __init__(self, spill_path: str, dataset: str, images_root: str):
        self.spill_path = spill_path
        self.dataset = dataset
        self.images_root = images_root
        self.n_rows = 0
        self._int_ids = array("q")
        self._int_rows = array("q")
        self._other: list[tuple[int, object]] = []  # (row, id) for ids that are not int64
        self._cols: dict[str, list] = {name: [] for name in _IMAGE_SPILL.names}
        self._writer = pa.ipc.new_stream(pa.OSFile(spill_path, "wb"), _IMAGE_SPILL, options=_SPILL_OPTIONS)
        self.ids: _IdTable | None = None

    def add(self, img: object) -> None:
        """One element of the `images` array; non-dicts and dicts without `id` are skipped (as coco_rows)."""
        if not isinstance(img, dict) or "id" not in img:
            return
        iid = img["id"]
        row = self.n_rows
        self.n_rows += 1
        is_int = type(iid) is int and _I64_MIN <= iid <= _I64_MAX
        if is_int:
            self._int_ids.append(iid)
            self._int_rows.append(row)
        else:
            self._other.append((row, iid))
        # The same rules, in the same order, as pipeline.sources.coco_rows (duplicates: see finish).
        name = str(img.get("file_name", ""))
        meta = {k: img[k] for k in ("width", "height", "file_name") if k in img}
        uri, error = "", ""
        if not name:
            error = "source: image has no file_name"
        elif _escapes(name):
            error = f"source: file_name {name!r} escapes the image root (absolute or '..')"
        else:
            uri = _join(self.images_root, name)
        c = self._cols
        c["id_text"].append(f"{iid}")
        c["id_repr"].append(repr(iid))
        c["id_int"].append(iid if is_int else None)
        c["uri"].append(uri)
        c["error"].append(error)
        c["meta"].append(json.dumps(meta))
        if len(c["id_text"]) >= _IMAGE_BATCH:
            self._flush()

    def _flush(self) -> None:
        if self._cols["id_text"]:
            self._writer.write_batch(pa.record_batch(self._cols, schema=_IMAGE_SPILL))
            self._cols = {name: [] for name in _IMAGE_SPILL.names}

    def finish(self, shard_images: int) -> _IdTable:
        """Close the spill and resolve ids: groups, duplicates, cross-shard annotation copies."""
        self._flush()
        self._writer.close()
        n = self.n_rows
        ids = np.frombuffer(self._int_ids, dtype=np.int64) if len(self._int_ids) else np.zeros(0, np.int64)
        rows = np.frombuffer(self._int_rows, dtype=np.int64) if len(self._int_rows) else np.zeros(0, np.int64)
        order = np.argsort(ids, kind="stable")  # stable: within one id, the earliest row comes first
        s_ids, s_rows = ids[order], rows[order]
        first = np.ones(len(s_ids), dtype=bool)
        first[1:] = s_ids[1:] != s_ids[:-1]
        uniq_ids, uniq_gid = s_ids[first], s_rows[first]
        row_gid = np.full(n, -1, dtype=np.int64)
        row_gid[s_rows] = uniq_gid[np.cumsum(first) - 1]
        dup_rows = set(s_rows[~first].tolist())  # for ints, equal values <=> equal str(id)
        table = _IdTable(n, shard_images, uniq_ids, uniq_gid, {}, row_gid, dup_rows)

        # Other ids (strings, floats, big ints, ...): Python equality for grouping, str() for duplicates.
        first_by_text: dict[str, int] = {}
        for row, iid in self._other:
            try:
                g = table._lookup_other(iid)
                if g < 0:
                    g = row
                    table.other_gid[iid] = g
            except TypeError:
                g = -1  # an unhashable id can match no annotation
            row_gid[row] = g
            text = f"{iid}"
            if text in first_by_text:
                dup_rows.add(row)
            else:
                first_by_text[text] = row
        # A string id "7" and an integer id 7 make the same image_id text: the later row is the dup.
        if len(s_ids):
            for text, row in first_by_text.items():
                if not _CANONICAL_INT.fullmatch(text) or not _I64_MIN <= int(text) <= _I64_MAX:
                    continue
                lo, hi = np.searchsorted(s_ids, int(text), "left"), np.searchsorted(s_ids, int(text), "right")
                if hi > lo:
                    group = [row, *s_rows[lo:hi].tolist()]
                    dup_rows.update(r for r in group if r != min(group))

        # A gid's annotations go to its own shard; rows of the same group in other shards need copies.
        shard_of_row = np.arange(n, dtype=np.int64) // shard_images
        ok = row_gid >= 0
        away = np.flatnonzero(ok & (row_gid // shard_images != shard_of_row))
        for r in away.tolist():
            table.extra_shards.setdefault(int(row_gid[r]), set()).add(int(shard_of_row[r]))
        self._int_ids = array("q")
        self._int_rows = array("q")
        self._other = []
        self.ids = table
        return table

    def read_rows(self) -> Iterator[pa.RecordBatch]:
        """The spilled image records, in file order."""
        with pa.OSFile(self.spill_path, "rb") as f:
            reader = pa.ipc.open_stream(f)
            yield from reader


# ----------------------------------------------------------------------------- annotation spills
class _PendingSpill:
    """Annotations read before any image (annotations-first JSON), kept on disk until ids resolve."""

    def __init__(self, path: str):
        self.path = path
        self._writer = None

    def write(self, ids: list, jsons: list[str]) -> None:
        if self._writer is None:
            self._writer = pa.ipc.new_stream(pa.OSFile(self.path, "wb"), _PENDING_SPILL, options=_SPILL_OPTIONS)
        id_int = [v if type(v) is int and _I64_MIN <= v <= _I64_MAX else None for v in ids]
        id_json = [None if i is not None else json.dumps(v) for i, v in zip(id_int, ids, strict=True)]
        self._writer.write_batch(pa.record_batch([id_int, id_json, jsons], schema=_PENDING_SPILL))

    def read(self) -> Iterator[tuple[list, list[str]]]:
        if self._writer is None:
            return
        self._writer.close()
        with pa.OSFile(self.path, "rb") as f:
            for batch in pa.ipc.open_stream(f):
                id_int = batch.column(0).to_pylist()
                id_json = batch.column(1).to_pylist()
                ids = [i if i is not None else json.loads(j) for i, j in zip(id_int, id_json, strict=True)]
                yield ids, batch.column(2).to_pylist()
        os.unlink(self.path)


class _AnnRouter:
    """Appends each annotation (as JSON) to the spill of the shard(s) whose rows carry its image id.

    Spills are Arrow IPC streams of (gid, ann). With more shards than ``_MAX_OPEN_SPILLS``, runs of
    consecutive shards share one spill ("bucket"), so open files stay bounded.
    """

    def __init__(self, ids: _IdTable, spill_dir: str):
        self.ids = ids
        self.spill_dir = spill_dir
        self.n_shards = ids.n_shards
        self.n_buckets = max(1, min(self.n_shards, _MAX_OPEN_SPILLS))
        self._writers: dict[int, pa.ipc.RecordBatchStreamWriter] = {}
        self.orphans = 0
        self.attached = 0
        # gid -> buckets beyond its own that need a copy (a duplicate id in another shard's bucket)
        self._extra_buckets: dict[int, list[int]] = {}
        for gid, shards in ids.extra_shards.items():
            own = self.bucket_of(gid // ids.shard_images)
            more = sorted({self.bucket_of(s) for s in shards} - {own})
            if more:
                self._extra_buckets[gid] = more
        self._extra_keys = np.array(sorted(self._extra_buckets), dtype=np.int64)

    def bucket_of(self, shard):
        return shard * self.n_buckets // max(self.n_shards, 1)

    def spill_path(self, bucket: int) -> str:
        return os.path.join(self.spill_dir, f"ann-{bucket:05d}.arrow")

    def route(self, image_ids: list, jsons: list[str]) -> None:
        gids = self.ids.lookup(image_ids)
        keep = np.flatnonzero(gids >= 0)
        self.orphans += len(gids) - len(keep)
        self.attached += len(keep)
        if not len(keep):
            return
        anns = pa.array(jsons, type=pa.string())
        gids_k = gids[keep]
        buckets = self.bucket_of(gids_k // self.ids.shard_images)
        if len(self._extra_keys):
            hit = np.flatnonzero(np.isin(gids_k, self._extra_keys))
            if len(hit):
                add_rows = [i for i in hit.tolist() for _ in self._extra_buckets[int(gids_k[i])]]
                add_buckets = [b for i in hit.tolist() for b in self._extra_buckets[int(gids_k[i])]]
                keep = np.concatenate([keep, keep[add_rows]])
                gids_k = np.concatenate([gids_k, gids_k[add_rows]])
                buckets = np.concatenate([buckets, np.array(add_buckets, dtype=np.int64)])
        order = np.argsort(buckets, kind="stable")  # stable: file order within a bucket
        b_sorted = buckets[order]
        starts = np.flatnonzero(np.r_[True, b_sorted[1:] != b_sorted[:-1]])
        ends = np.r_[starts[1:], len(order)]
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            sel = order[s:e]
            b = int(b_sorted[s])
            w = self._writers.get(b)
            if w is None:
                w = pa.ipc.new_stream(pa.OSFile(self.spill_path(b), "wb"), _ANN_SPILL, options=_SPILL_OPTIONS)
                self._writers[b] = w
            batch = pa.record_batch([pa.array(gids_k[sel]), anns.take(pa.array(keep[sel]))], schema=_ANN_SPILL)
            w.write_batch(batch)

    def close(self) -> None:
        for w in self._writers.values():
            w.close()

    def read_bucket(self, bucket: int) -> pa.Table:
        """All (gid, ann) of one bucket, in file order (empty when it received none)."""
        path = self.spill_path(bucket)
        if not os.path.exists(path):
            return _ANN_SPILL.empty_table()
        with pa.OSFile(path, "rb") as f:
            table = pa.ipc.open_stream(f).read_all()
        os.unlink(path)  # the table is in memory; free the disk as shards are written
        return table


# ----------------------------------------------------------------------------- shard assembly
class _RowFeed:
    """Hands out the spilled image records in consecutive slices of a given length."""

    def __init__(self, batches: Iterator[pa.RecordBatch]):
        self._batches = batches
        self._buf: list[pa.RecordBatch] = []
        self._have = 0

    def take(self, n: int) -> pa.Table:
        while self._have < n:
            b = next(self._batches)
            self._buf.append(b)
            self._have += b.num_rows
        t = pa.Table.from_batches(self._buf, schema=_IMAGE_SPILL)
        head, rest = t.slice(0, n), t.slice(n)
        self._buf = rest.to_batches()
        self._have = rest.num_rows
        return head.combine_chunks()


def _write_shards(root, images: _ImageTable, router: _AnnRouter, dataset: str, meter: _Progress):
    """Write every shard (one bucket's spill in memory at a time); return (shard entries, error rows)."""
    ids = images.ids
    S = ids.shard_images
    feed = _RowFeed(images.read_rows())
    entries: list[dict] = []
    error_rows = 0
    bucket_loaded, bucket_table = -1, None
    for shard in range(ids.n_shards):
        b = router.bucket_of(shard)
        if b != bucket_loaded:
            bucket_table = None  # drop the previous bucket before loading the next
            bucket_table = router.read_bucket(b)
            bucket_loaded = b
        lo = shard * S
        n = min(S, ids.n_rows - lo)
        rows = feed.take(n)
        data, n_anns, n_err = _shard_parquet(rows, lo, ids, bucket_table, dataset)
        name = f"shard-{shard:05d}.parquet"
        size = root.write_bytes_atomic(name, memoryview(data) if root.is_local else data.to_pybytes())
        del data
        _release_arrow_memory()
        entries.append({"path": name, "rows": n, "annotations": n_anns, "bytes": size})
        error_rows += n_err
        meter.shard(shard + 1, ids.n_shards)
    return entries, error_rows


def _shard_parquet(rows: pa.Table, first_row: int, ids: _IdTable, anns: pa.Table, dataset: str):
    """Parquet bytes of one shard: rows ``first_row …`` (spilled records) joined with their annotations."""
    n = rows.num_rows
    row_no = np.arange(first_row, first_row + n, dtype=np.int64)
    id_int = rows.column("id_int")
    if id_int.null_count == 0:
        order = np.argsort(id_int.to_numpy(), kind="stable")
    else:
        ints = id_int.to_pylist()
        texts = rows.column("id_text").to_pylist()
        order = np.array(
            sorted(range(n), key=lambda i: (0, ints[i], "") if ints[i] is not None else (1, 0, texts[i])),
            dtype=np.int64,
        )
    rows = rows.take(pa.array(order))
    row_no = row_no[order]
    gid = ids.row_gid[row_no]

    image_id = pc.binary_join_element_wise(f"{dataset}/", rows.column("id_text"), "")
    uri, error = rows.column("uri"), rows.column("error")
    dups = [i for i, r in enumerate(row_no.tolist()) if r in ids.dup_rows] if ids.dup_rows else []
    if dups:
        image_id, uri, error = image_id.to_pylist(), uri.to_pylist(), error.to_pylist()
        reprs = rows.column("id_repr").to_pylist()
        texts = rows.column("id_text").to_pylist()
        for i in dups:
            image_id[i] = f"{dataset}/{texts[i]}#dup{int(row_no[i])}"
            error[i] = f"source: image id {reprs[i]} appears more than once in the COCO JSON"
            uri[i] = ""
        image_id, uri, error = pa.array(image_id, pa.string()), pa.array(uri, pa.string()), pa.array(error, pa.string())
    n_err = n - pc.sum(pc.equal(error, "")).as_py() if n else 0

    a_gid = anns.column("gid").to_numpy()
    a_order = np.argsort(a_gid, kind="stable")  # stable: each image's annotations stay in file order
    a_sorted = a_gid[a_order]
    a_text = anns.column("ann")

    sink = pa.BufferOutputStream()
    n_anns = 0
    # Only `dataset` repeats; dictionary-encoding the unique strings would just waste memory and time.
    with pq.ParquetWriter(sink, ROW_SCHEMA, compression="zstd", use_dictionary=["dataset"]) as writer:
        for s in range(0, n, _ROW_GROUP):
            e = min(n, s + _ROW_GROUP)
            g = gid[s:e]
            lo = np.searchsorted(a_sorted, g, "left")
            hi = np.searchsorted(a_sorted, g, "right")
            lens = np.where(g >= 0, hi - lo, 0)
            offsets = np.zeros(len(g) + 1, dtype=np.int64)
            np.cumsum(lens, out=offsets[1:])
            total = int(offsets[-1])
            n_anns += total
            pick = np.repeat(lo - offsets[:-1], lens) + np.arange(total, dtype=np.int64)
            values = a_text.take(pa.array(a_order[pick])).combine_chunks() if total else pa.array([], pa.string())
            lists = pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), values)
            # ", ".join of json.dumps(ann) inside [] is exactly json.dumps(list_of_anns).
            joined = pc.binary_join_element_wise("[", pc.binary_join(lists, ", "), "]", "")
            table = pa.table(
                {
                    "image_id": image_id.slice(s, e - s),
                    "uri": uri.slice(s, e - s),
                    "dataset": pa.array([dataset] * (e - s), pa.string()),
                    "annotations": joined,
                    "meta": rows.column("meta").slice(s, e - s),
                    "error": error.slice(s, e - s),
                },
                schema=ROW_SCHEMA,
            )
            writer.write_table(table, row_group_size=_ROW_GROUP)
    return sink.getvalue(), n_anns, int(n_err)


def _release_arrow_memory() -> None:
    """Hand freed Arrow buffers back to the OS (mimalloc/jemalloc keep them, so RSS would creep up)."""
    pa.default_memory_pool().release_unused()


# ----------------------------------------------------------------------------- progress
class _Progress:
    """Throttled progress lines on stderr (every ``_PROGRESS_EVERY_S``); silent when disabled."""

    def __init__(self, enabled: bool, total_bytes: int, clock: Callable[[], float] = time.monotonic):
        self.enabled = enabled
        self.total = total_bytes
        self.clock = clock
        self.t0 = clock()
        self.last = self.t0
        self.bytes_read = 0

    def _say(self, msg: str) -> None:
        print(f"lift3d index [{self.clock() - self.t0:7.1f}s] {msg}", file=sys.stderr, flush=True)

    def tick(self, images: int, annotations: int, force: bool = False) -> None:
        now = self.clock()
        if not self.enabled or (not force and now - self.last < _PROGRESS_EVERY_S):
            return
        self.last = now
        pct = f" ({100 * self.bytes_read / self.total:.0f}%)" if self.total else ""
        self._say(
            f"read {self.bytes_read / 1e6:,.0f} of {self.total / 1e6:,.0f} MB{pct}: "
            f"{images:,} images, {annotations:,} annotations"
        )

    def shard(self, done: int, total: int) -> None:
        now = self.clock()
        if self.enabled and (now - self.last >= _PROGRESS_EVERY_S or done == total):
            self.last = now
            self._say(f"wrote {done:,} of {total:,} shards")

    def done(self, index: dict) -> None:
        if self.enabled:
            c = index["counts"]
            self._say(
                f"done: {c['images']:,} images, {c['annotations']:,} annotations "
                f"({c['orphan_annotations']:,} orphan), {c['error_rows']:,} error rows, {c['shards']:,} shards"
            )
