"""`lift3d index`: a huge COCO / Objects365 instances JSON → Parquet shards, in bounded memory.

``json.load`` of Objects365 train (~1.7 M images, ~25 M boxes, several GB of JSON) needs tens of GB
of RAM on one machine, so million-scale runs read an index built once by :func:`build_index`::

    out/shard-00000.parquet …  ROW_SCHEMA rows (pipeline.sources), one per image
    out/categories.json        the JSON's `categories` (the dicts that have an `id`)
    out/index.json             counts, the shard list, the source's fingerprint; written last = done

The rows are the ones :func:`pipeline.sources.coco_rows` makes from the same JSON: same image ids
and uris, the same error rules (hostile or missing file_name, a repeated id becomes
``<dataset>/<id>#dup<N>``, N its row or the next number no id of the JSON uses:
:func:`pipeline.sources.dup_numbers`), each image's annotations in file order (the annotations
string is byte-identical to coco_rows'). The output is sorted by image id (integer ids
numerically, then other ids by text, a duplicate right after its original) and cut into shards of
``shard_images`` rows; index.json lists each shard's first and last image id.

How memory stays bounded:

- One streaming parse (ijson, C backend) yields images, annotations and categories in file order
  (:class:`_Prefixes`), whatever the order of the top-level keys.
- Per image only its id, row number and output rank stay in memory (~32 bytes for an integer id);
  the rest of each image record goes to a spill file on local temp disk as it is read.
- Each annotation is serialised as it is read and appended to the spill of its bucket (a run of
  consecutive output rows; at most ``_MAX_OPEN_SPILLS`` buckets); its image is found by a
  vectorised search over the sorted ids. When the JSON puts annotations before images, they are
  spilled as they come and routed once the images are known (a pass over the local spill, not a
  second parse of the JSON).
- Shards are assembled one bucket at a time: peak memory is a few times one bucket's annotation
  JSON (``max(4096, images / 128)`` images' worth) plus one compressed shard while it is handed
  to the output root, whatever the JSON's size (up to the id table).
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

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.config import normal_url
from pipeline.sources import (
    COCO_SIZE,
    EXACT_URI,
    JSON_TYPE_WORDS,
    ROW_SCHEMA,
    SourceError,
    SourceRows,
    _dataset_name,
    _escapes,
    _join,
    _text,
    check_categories,
    coco_file_name,
    coco_id_text,
    dup_numbers,
    left_out_images_note,
    mixed_files_error,
    no_file_name,
    some_names,
)
from pipeline.storage import open_root, open_url, store_fs

__all__ = ["INDEX_FORMAT", "build_index", "index_rows", "list_shards", "read_index", "source_fingerprint"]

INDEX_FORMAT = "lift3d.coco_index"
INDEX_VERSION = 1

_IMAGES, _ANNS, _CATS = "images.item", "annotations.item", "categories.item"
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1
_READ_SIZE = 256 << 10  # ijson builds every item of one read before yielding any
_IMAGE_BATCH = 16_384  # image records per spill batch
_ANN_BATCH = 8192  # annotations serialised between two routing steps
_ROW_GROUP = 4_096  # rows per Parquet row group (the unit a reader can split a shard into)
_MAX_OPEN_SPILLS = 128  # open spill files at once; shards beyond that share a spill
_PIECE_BYTES = 64 << 20  # spilled annotations are merged into arrays of about this size
_PROGRESS_EVERY_S = 10.0

_IMAGE_SPILL = pa.schema(
    [
        ("row", pa.int64()),  # position among the image rows, in file order
        ("id_text", pa.string()),  # f"{id}": what the row's image_id is made of
        ("id_repr", pa.string()),  # repr(id): what the duplicate-id message quotes
        ("uri", pa.string()),
        ("error", pa.string()),
        ("meta", pa.string()),
    ]
)
_ANN_SPILL = pa.schema([("gid", pa.int64()), ("ann", pa.string())])
# Annotations read before any image: their image id as int64, or as JSON when it is not one.
_PENDING_SPILL = pa.schema([("id_int", pa.int64()), ("id_json", pa.string()), ("ann", pa.string())])
_SPILL_OPTIONS = pa.ipc.IpcWriteOptions(compression="lz4")
_CANONICAL_INT = re.compile(r"0|-?[1-9][0-9]*")  # the texts str(int) gives: no "-0", no leading 0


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
    stem). ``shard_images``: rows per shard (memory hardly depends on it: one compressed shard
    is held while it is handed to ``out``). ``storage_options`` apply to both the JSON and
    ``out``. ``tmp_dir``: local folder for the spill files (default: the system temp dir; they
    take about a third of the JSON's size, lz4-compressed).

    Raises :class:`pipeline.sources.SourceError` when the JSON is missing, not valid JSON, or has
    no ``images`` list, and ``ValueError`` for a bad ``shard_images``.
    """
    if not isinstance(shard_images, int) or isinstance(shard_images, bool) or shard_images < 1:
        raise ValueError(f"shard_images must be a positive integer, got {shard_images!r}")
    ijson = _require_ijson()
    opts = dict(storage_options or {})
    ds = _dataset_name(dataset, annotations)
    fingerprint = source_fingerprint(annotations, opts)
    try:
        root = open_root(out, opts)
    except ValueError as e:  # a file where the folder should be: it is --out
        raise ValueError(f"--out: {str(e).removeprefix('root ')}") from None
    if root.exists("run.json"):  # writer.RUN_JSON; a typo'd --out replaced a run's categories.json (QA)
        raise ValueError(
            f"--out {out} is the output root of a lift3d run (it holds run.json): the index's files would "
            "replace the run's categories.json; index into a folder of its own"
        )
    _check_index_out(root, out, annotations, images_root)
    # A rebuild must never leave an old index.json describing a half-written set of shards.
    root.remove_many(["index.json"])
    meter = _Progress(enabled=progress, total_bytes=fingerprint["size"])

    with tempfile.TemporaryDirectory(prefix="lift3d-index-", dir=tmp_dir) as spill_dir:
        images = _ImageTable(spill_dir, ds, images_root)
        router: _AnnRouter | None = None
        pending = _PendingSpill(os.path.join(spill_dir, "pending.arrow"))
        raw_categories: list = []
        raw_image_items = 0
        batch_ids: list = []
        batch_json: list[str] = []
        n_annotations = 0
        ann_not_objects = 0
        left_out: dict[str, list[int]] = {"without_id": [], "not_objects": []}  # images entries giving no row
        dumps = _fast_dumps()
        run_tag, seen_tags = "", set()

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
            started: set[str] = set()
            for tag, item in _tagged_items(annotations, opts, meter, started):
                if tag != run_tag:  # arrays are contiguous: a tag seen before means a repeated key
                    if tag in seen_tags:  # (the one-parse reader tells two in a row too: _Prefixes)
                        raise SourceError(_repeated_key(tag.split(".")[0]))
                    seen_tags.add(tag)
                    run_tag = tag
                if tag == _ANNS:
                    if type(item) is not dict:
                        ann_not_objects += 1
                        continue
                    if router is None and images.n_rows:
                        # Annotations after images: the images array is complete (arrays are
                        # contiguous), so ids can be resolved from here on, without a spill pass.
                        router = _AnnRouter(images.finish(shard_images), spill_dir)
                    batch_ids.append(_annotation_key(item))
                    batch_json.append(dumps(item))
                    n_annotations += 1
                    if len(batch_json) >= _ANN_BATCH:
                        flush()
                        meter.tick(images.n_rows, n_annotations)
                elif tag == _IMAGES:
                    if not isinstance(item, dict) or "id" not in item:  # as coco_rows: no row, in a note
                        left_out["not_objects" if not isinstance(item, dict) else "without_id"].append(raw_image_items)
                    raw_image_items += 1
                    images.add(item)
                    if images.n_rows % _IMAGE_BATCH == 0:
                        meter.tick(images.n_rows, n_annotations)
                else:
                    raw_categories.append(item)
            flush()
            # What the arrays' items cannot tell: a top-level value that is no array yields no items. Looked
            # up in a second parse only for a key that is there and gave none (an empty list, or no list),
            # or with no images (a COCO captions file has no `categories`: no second pass, review).
            items = {
                "images": raw_image_items,
                "annotations": n_annotations + ann_not_objects,
                "categories": len(raw_categories),
            }
            asked = {key for key, n in items.items() if not n and (key in started or not _multi_prefix_works())}
            kinds = _top_level_kinds(annotations, opts) if asked else {}
        except FileNotFoundError:
            raise SourceError(f"source.annotations: file not found: {annotations}") from None
        except ijson.JSONError as e:
            raise SourceError(_invalid_json(annotations, opts, e)) from None
        except UnicodeDecodeError as e:
            raise SourceError(_not_utf8(annotations, e)) from None
        except RecursionError:  # an item nested too deeply to serialise (json.load refuses it too)
            raise SourceError("source.annotations: the JSON nests too deeply to read") from None

        if raw_image_items == 0 and kinds.get("images") != "start_array":
            raise SourceError("source.annotations: a COCO JSON needs an `images` list")
        # `annotations` of another type was read as none without a word, as the coco source did (QA)
        not_lists = {
            k: JSON_TYPE_WORDS.get(kinds[k], "a value")
            for k in ("annotations", "categories")
            if kinds.get(k) not in (None, "start_array", "null")
        }
        categories = check_categories(raw_categories, f"source.annotations ({annotations})")
        if router is None:
            router = _AnnRouter(images.finish(shard_images), spill_dir)
            for ids, jsons in pending.read():
                router.route(ids, jsons)
        router.close()
        meter.tick(images.n_rows, n_annotations, force=True)

        shard_entries = _write_shards(root, images, router, ds, meter)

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
            "error_rows": sum(e["error_rows"] for e in shard_entries),
            "duplicate_ids": len(images.ids.dup_rows),
            "categories": len(categories),
            "shards": len(shard_entries),
            "images_entries": raw_image_items,
            "images_without_id": len(left_out["without_id"]),
            "images_not_objects": len(left_out["not_objects"]),
            "annotations_not_objects": ann_not_objects,
        },
        # The first entries of each kind left out, for the notes (index_notes).
        "left_out": {k: v[:3] for k, v in left_out.items()},
        "not_lists": not_lists,  # top-level fields of another type than a list: {key: its type in words}
        "shards": shard_entries,
    }
    root.write_bytes_atomic("index.json", json.dumps(index, indent=1).encode())
    meter.done(index)
    return index


def _same_file(a: str, b: str) -> bool:
    """Whether two spellings of a JSON's path name the same file (local paths made absolute)."""
    local = lambda p: p if "://" in p else os.path.abspath(os.path.expanduser(p))  # noqa: E731
    return local(a) == local(b)


def _same_folder(a: str, b: str) -> bool:
    """Whether two spellings of a folder name the same one: _same_file's, and a URL as its store names it,
    without a trailing slash (`s3://b/train/` is `S3://b/train`: review)."""
    url = lambda p: normal_url(p).rstrip("/") if "://" in p else p  # noqa: E731
    return _same_file(url(a), url(b))


def _check_index_out(root, out: str, annotations: str, images_root: str) -> None:
    """Refuse an --out that holds the index of another JSON (or of this one with another images root), or (a
    folder, an S3 prefix) files of its own: the index replaced it without a word, and the runs of that index
    then lifted the other dataset's images into their roots under the same config hash (QA). The same JSON's
    index is rebuilt (a new version of the file); a rebuild killed before its index.json (shards,
    categories.json) is taken up again."""
    if root.exists("index.json"):
        try:
            doc = json.loads(root.read_bytes("index.json"))
            there, images_there = (doc.get("source") or {}).get("path"), doc.get("images_root")
        except (ValueError, AttributeError):
            there = images_there = None
        if isinstance(there, str) and not _same_file(there, annotations):
            raise ValueError(
                f"--out {out} holds the index of another JSON ({there}): index {annotations} into a folder of "
                "its own (or remove that index first)"
            )
        # Another --images repointed the index without a word: the roots of its runs would go on with the
        # files of another folder under the same image ids (QA).
        if isinstance(there, str) and isinstance(images_there, str) and not _same_folder(images_there, images_root):
            raise ValueError(
                f"--out {out} holds this JSON's index with its images under {images_there}, not {images_root}: "
                "runs of it would read other files under the same image ids; index into a folder of its own (or "
                "remove that index first)"
            )
        return
    names = root.top_names()  # one page of an S3 prefix's listing; None: a store with no bounded listing
    own = [n for n in names or () if not n.startswith(".") and n != "categories.json" and not _SHARD_NAME.fullmatch(n)]
    if own:
        raise ValueError(f"--out {out} holds files of its own ({some_names(own)}): index into a new or empty folder")


_SHARD_NAME = re.compile(r"shard-\d+\.parquet")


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
            f"{index_dir}: index version {index.get('version')!r}, this lift3d reads version "
            f"{INDEX_VERSION}; rebuild it with `lift3d index`"
        )
    return index


def index_notes(index: dict, where: str) -> list[str]:
    """The notes a `coco` source gives on its JSON (sources.coco_rows), from an index's index.json:
    images entries that give no image, annotations that belong to none or are not objects."""
    c, first = index.get("counts", {}), index.get("left_out", {})
    notes = []
    n_no_id, n_not_dict = int(c.get("images_without_id") or 0), int(c.get("images_not_objects") or 0)
    if n_no_id or n_not_dict:
        notes.append(
            left_out_images_note(
                where,
                int(c.get("images_entries") or 0),
                first.get("without_id", []),
                n_no_id,
                first.get("not_objects", []),
                n_not_dict,
            )
        )
    if c.get("orphan_annotations"):
        notes.append(
            f"note: {where}: {c['orphan_annotations']} annotation(s) name an image_id that no image has; they "
            "belong to no image and are not used"
        )
    if c.get("annotations_not_objects"):
        n = c["annotations_not_objects"]
        notes.append(f"note: {where}: {n} `annotations` entries are not objects and are not used")
    for key, kind in (index.get("not_lists") or {}).items():  # as sources.coco_rows words it
        notes.append(f"note: {where}: its `{key}` is {kind}, not a list: no {key} are read from it")
    return notes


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
    return SourceRows(table, read_index_categories(index_dir, storage_options), index["counts"]["orphan_annotations"])


def read_index_categories(index_dir: str, storage_options: dict | None = None) -> list[dict]:
    """An index's category table (its categories.json), checked."""
    root = open_root(index_dir, storage_options)
    return check_categories(json.loads(root.read_bytes("categories.json")), f"{index_dir}/categories.json")


def source_fingerprint(path: str, storage_options: dict | None = None) -> dict:
    """``{"path", "size", "mtime", "sha256"}`` of a source file; sha256 is over ``"<size>:<mtime>"``.

    Cheap (one stat) and changes whenever the file is rewritten, so a run can tell that an index
    was built from another version of the JSON. :class:`SourceError` when the file is missing.
    """
    fs, fs_path = store_fs(path, storage_options)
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
        # A top-level key's value starts with an event at the key's path right after the top-level map
        # key's event (path ""): counted per key, a second one is a repeated key, even two arrays in a
        # row, whose items would read as one array (json.load keeps only the last).
        self._keys = {p.removesuffix(".item") for p in paths}
        self._previous: object = None
        self.repeated: str | None = None
        self.started: set[str] = set()  # the keys whose value began (an array or not)

    def __eq__(self, other: object) -> bool:
        if self._previous == "" and other in self._keys:
            if other in self.started:
                self.repeated = self.repeated or other  # type: ignore[assignment]
            self.started.add(other)  # type: ignore[arg-type]
        self._previous = other
        if other in self.paths:
            self.tags.append(other)  # type: ignore[arg-type]
            return True
        return False


def _repeated_key(key: str) -> str:
    return (
        f"source.annotations: the JSON has more than one top-level `{key}` key (json.load would keep only the last one)"
    )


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


def _tagged_items(
    path: str, opts: dict, meter: _Progress, started: set[str] | None = None
) -> Iterator[tuple[str, object]]:
    """``(tag, item)`` for every element of the top-level images/annotations/categories arrays.

    One parse in file order; on an ijson that does not honour :class:`_Prefixes` (a future
    version), one parse per array instead, images first. started: filled with the top-level keys
    (of those three) whose value the parse met, array or not, when the one parse tells.
    """
    import ijson

    if _multi_prefix_works():
        prefixes = _Prefixes((_IMAGES, _ANNS, _CATS))
        pop = prefixes.tags.popleft
        with open_url(path, opts, stream=True) as f:
            _skip_bom(f)
            for item in ijson.items(_CountingReader(f, meter), prefixes, use_float=True, buf_size=_READ_SIZE):
                if prefixes.repeated:
                    raise SourceError(_repeated_key(prefixes.repeated))
                yield pop(), item
        if prefixes.repeated:  # a repeated key whose value held no item
            raise SourceError(_repeated_key(prefixes.repeated))
        if started is not None:
            started.update(prefixes.started)
        return
    print(
        "lift3d index: this ijson cannot match several prefixes; parsing the JSON once per array",
        file=sys.stderr,
    )
    for tag in (_IMAGES, _ANNS, _CATS):
        with open_url(path, opts, stream=True) as f:
            _skip_bom(f)
            for item in ijson.items(_CountingReader(f, meter), tag, use_float=True, buf_size=_READ_SIZE):
                yield tag, item


def count_images(path: str, storage_options: dict | None = None) -> int:
    """How many rows a COCO JSON's `images` array gives (dicts with an `id`, as coco_rows and the
    index count them), streamed: constant memory whatever the file's size."""
    ijson = _require_ijson()
    n = 0
    try:
        with open_url(path, storage_options, stream=True) as f:
            _skip_bom(f)
            for item in ijson.items(_CountingReader(f), _IMAGES, use_float=True, buf_size=_READ_SIZE):
                n += type(item) is dict and "id" in item
    except FileNotFoundError:
        raise SourceError(f"source.annotations: file not found: {path}") from None
    except ijson.JSONError as e:
        raise SourceError(_invalid_json(path, storage_options, e)) from None
    except UnicodeDecodeError as e:
        raise SourceError(_not_utf8(path, e)) from None
    return n


def _invalid_json(path: str, storage_options: dict | None, e: Exception) -> str:
    """The error of a COCO JSON the parser refused; an empty file (or only whitespace) says so: yajl
    called it a "premature EOF" (QA)."""
    try:
        with open_url(path, storage_options) as f:
            _skip_bom(f)
            while (chunk := f.read(1 << 16)) and not chunk.strip():
                pass
            empty = not chunk
    except (OSError, ValueError):
        empty = False
    if empty:
        return "source.annotations: the file is empty (a COCO JSON is an object with an `images` list)"
    if "integer overflow" in str(e):  # yajl's own limit, not the JSON's: json.load reads such numbers
        return (
            f"source.annotations: an integer in the JSON lies beyond 64 bits, which the streaming parser cannot "
            f"read ({_one_line(e)}); read the JSON as `source: {{type: coco}}` (whole, in memory), which takes it"
        )
    return f"source.annotations: not valid JSON ({_one_line(e)})"


def _not_utf8(path: str, e: UnicodeDecodeError) -> str:
    # ijson's C backend turns a \udcXX escape (json.dumps of a file name os.listdir read from bytes
    # that are not UTF-8) into bytes it then cannot decode; json.load, as the coco source reads, takes it.
    return (
        f"source.annotations: {path} cannot be streamed: it is not UTF-8, or a string in it is a lone "
        f"surrogate (a \\udcXX escape, as json.dumps writes a file name that is not UTF-8) ({e}). Rename such "
        "files, or read the JSON as `source: {type: coco}` (whole, in memory), which takes those names"
    )


def _top_level_kinds(path: str, opts: dict) -> dict[str, str]:
    """The ijson event that starts the (last) value of each top-level key of the JSON's object:
    ``start_array``, ``start_map``, ``string``, ``number``, ``boolean``, ``null``; {} for a JSON that is
    no object."""
    import ijson

    kinds: dict[str, str] = {}
    with open_url(path, opts, stream=True) as f:
        _skip_bom(f)
        events = ijson.parse(_CountingReader(f), buf_size=_READ_SIZE)
        first = next(events, None)
        if first is None or first[1] != "start_map":
            return {}
        for prefix, event, value in events:
            if prefix == "" and event == "map_key":
                kinds[value] = next(events)[1]
    return kinds


@functools.cache
def _fast_dumps() -> Callable[[object], str]:
    """``json.dumps`` with default arguments, without its per-call encoder set-up (~2x faster).

    Builds the C encoder json.dumps builds on every call, once; falls back to json.dumps if this
    Python's encoder differs (checked against json.dumps on a sample).
    """
    try:
        from json.encoder import c_make_encoder, encode_basestring_ascii

        encoder = c_make_encoder(
            None, json.JSONEncoder().default, encode_basestring_ascii, None, ": ", ", ", False, False, True
        )

        def dumps(obj: object) -> str:
            return "".join(encoder(obj, 0))

        sample = {
            "id": 1,
            "bbox": [0.1, 2.5e-07, 1e22, -3],
            "s": 'é"\\',
            "n": None,
            "t": True,
            "d": {"k": []},
        }
        if dumps(sample) == json.dumps(sample):
            return dumps
    except (ImportError, TypeError):
        pass
    return json.dumps


def _may_escape(name: str) -> bool:
    """Cheap necessary condition for sources._escapes (which builds a PurePosixPath, ~10 µs)."""
    return name[:1] in ("/", "\\", "~") or "://" in name or ".." in name


def _one_line(e: Exception) -> str:
    """yajl's error on one line: the message, the text around the fault, and a hint for NaN."""
    lines = [x.strip() for x in str(e).splitlines() if x.strip()]
    if not lines:
        return type(e).__name__
    context = [x for x in lines[1:] if "(right here)" not in x]
    text = f"{lines[0]} near {context[0]!r}" if context else lines[0]
    if context and re.search(r"\b(NaN|-?Infinity)\b", context[0]):
        text += (
            "; NaN and Infinity are not JSON: json.load (a `coco` source) accepts them, a streaming "
            "parse does not, so write them as null"
        )
    return text


def _skip_bom(f) -> None:
    """Step over a leading UTF-8 byte-order mark (Windows tools write one), as json.load does."""
    if f.read(3) != b"\xef\xbb\xbf":
        f.seek(0)


MAX_DEPTH = 512
"""Deepest nesting of arrays and objects `lift3d index` reads (a COCO JSON nests 5 deep): ijson keeps a
prefix string a level, so memory grew with the square of the depth (a 200 KB file of 100 000 nested
lists was killed for memory with no message, QA)."""


_JSON_SPECIAL = np.zeros(256, np.bool_)
_JSON_SPECIAL[list(b'"[]{}')] = True
_JSON_STEP = np.zeros(256, np.int8)
_JSON_STEP[list(b"[{")] = 1
_JSON_STEP[list(b"]}")] = -1


class _DepthGuard:
    """The nesting depth of a JSON byte stream, chunk by chunk (brackets inside strings, and escaped
    quotes, counted right across chunk boundaries); SourceError beyond MAX_DEPTH, before the parser
    reaches that part of the stream. Vectorised over the chunk's quotes and brackets only (a few
    percent of a COCO JSON's bytes); a chunk with a backslash (an escape) takes every byte."""

    def __init__(self) -> None:
        self.depth = 0
        self.in_string = False
        self.backslashes = 0  # the run of backslashes that ended the last chunk
        self.deepest = 0

    def feed(self, data: bytes) -> None:
        if not data:
            return
        b = np.frombuffer(data, np.uint8)
        if self.backslashes or data.find(b"\\") >= 0:
            c, quote = self._escaped(b)
        else:
            c = b[np.flatnonzero(_JSON_SPECIAL[b])]
            quote = c == 0x22
        # Inside a string from an opening quote to its closing one: the parity of the quotes before.
        before = np.cumsum(quote, dtype=np.int64) - quote
        inside = (before + self.in_string) % 2 == 1
        if c.size:
            depth = self.depth + np.cumsum(np.where(inside, 0, _JSON_STEP[c]), dtype=np.int64)
            self.deepest = max(self.deepest, int(depth.max()))
            self.depth = int(depth[-1])
        self.in_string = bool((int(np.count_nonzero(quote)) + self.in_string) % 2)
        if self.deepest > MAX_DEPTH:
            raise SourceError(
                f"source.annotations: the JSON nests too deeply to read (deeper than {MAX_DEPTH} arrays or objects; "
                "a COCO JSON nests 5 deep)"
            )

    def _escaped(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(every byte, its unescaped quotes) of a chunk with backslashes: a quote after an odd run of
        them (which may have begun in the last chunk) is part of its string."""
        pos = np.arange(b.size)
        last = np.maximum.accumulate(np.where(b != 0x5C, pos, -1 - self.backslashes))  # latest non-backslash ≤ i
        quotes = np.flatnonzero(b == 0x22)
        run = quotes - 1 - np.concatenate(([-1 - self.backslashes], last))[quotes]  # backslashes right before
        quote = np.zeros(b.size, np.bool_)
        quote[quotes[run % 2 == 0]] = True
        self.backslashes = b.size - 1 - int(last[-1])  # the run ending this chunk (with the last one's)
        return b, quote


class _CountingReader:
    """A file wrapper that reports bytes read to the progress meter and checks the nesting depth."""

    def __init__(self, f, meter: _Progress | None = None):
        self._f = f
        self._meter = meter
        self._depth = _DepthGuard()

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if self._meter is not None:
            self._meter.bytes_read += len(data)
        self._depth.feed(data)
        return data


# ----------------------------------------------------------------------------- images and ids
@dataclass
class _IdTable:
    """Image ids resolved once all images are read.

    ``gid``: a row number naming an id group (the first row whose id has the same text,
    sources.coco_id_text, as coco_rows groups them: duplicates, and 7 with "7", share a group and all
    get its annotations). ``rank``: a row's place in the output order, by id (integers numerically
    first, then other ids by text, ties in file order). Output shard ``k`` holds ranks
    ``[k·shard_images, …)``; spill bucket ``b`` holds ranks ``[b·bucket_rows, …)``.
    """

    n_rows: int
    shard_images: int
    bucket_rows: int
    uniq_ids: np.ndarray  # (U,) int64, sorted
    uniq_gid: np.ndarray  # (U,) int64
    other_gid: dict[str, int]  # the text of a non-int64 id -> gid
    row_gid: np.ndarray  # (n_rows,) int64: each row's gid
    rank: np.ndarray  # (n_rows,) int64: each row's output position
    dup_rows: dict[int, int]  # row -> N: rows whose image_id becomes "<id>#dup<N>" (same str(id) as an earlier row)
    extra_buckets: dict[int, list[int]] = field(default_factory=dict)  # gid -> other buckets of its rows
    mixed_rows: set[int] = field(default_factory=set)  # rows of an id repeated with another file: errors

    @property
    def n_shards(self) -> int:
        return -(-self.n_rows // self.shard_images)

    @property
    def n_buckets(self) -> int:
        return -(-self.n_rows // self.bucket_rows)

    def lookup(self, values: list) -> np.ndarray:
        """(N,) int64 gids of annotations' _annotation_key values; -1 for an id no image has."""
        n = len(values)
        if n and all(type(v) is int for v in values):  # the common case: one vectorised search
            try:
                gids = self._lookup_ints(np.array(values, dtype=np.int64))
            except OverflowError:
                gids = None
            if gids is not None:
                if self.other_gid:  # e.g. an image id "7" matches annotation image_id 7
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

    def _lookup_other(self, key: int | str | None) -> int:
        """gid of an annotation key (_annotation_key) by its text: an int 7 that no int id has may be
        an image "7"'s; -1 when no image has it."""
        if key is None:
            return -1
        key = key if isinstance(key, str) else coco_id_text(key)
        g = self.other_gid.get(key)
        if g is not None:
            return g
        if _CANONICAL_INT.fullmatch(key) and _I64_MIN <= int(key) <= _I64_MAX:  # "7" is image 7's id
            return int(self._lookup_ints(np.array([int(key)], dtype=np.int64))[0])
        return -1


def _annotation_key(ann: dict) -> int | str | None:
    """What an annotation's image_id is looked up by: an int64 as it is (equal ints, equal texts), any
    other id as its text (sources.coco_id_text), None when it has none (it matches no image)."""
    if "image_id" not in ann:
        return None
    v = ann["image_id"]
    return v if type(v) is int and _I64_MIN <= v <= _I64_MAX else coco_id_text(v)


class _ImageTable:
    """Collects image rows in file order: ids in memory, the rest of each record spilled to disk."""

    def __init__(self, spill_dir: str, dataset: str, images_root: str):
        self.spill_dir = spill_dir
        self.spill_path = os.path.join(spill_dir, "images.arrow")
        self.dataset = dataset
        self.images_root = images_root
        self.n_rows = 0
        self._int_ids = array("q")
        self._int_rows = array("q")
        self._name_hash = array("q")  # hash() of each row's file name: repeats of an id are compared (finish)
        self._other: list[tuple[int, object]] = []  # (row, id) for ids that are not int64
        self._cols: dict[str, list] = {name: [] for name in _IMAGE_SPILL.names}
        self._writer = pa.ipc.new_stream(pa.OSFile(self.spill_path, "wb"), _IMAGE_SPILL, options=_SPILL_OPTIONS)
        self.ids: _IdTable | None = None
        self._dumps = _fast_dumps()

    def add(self, img: object) -> None:
        """One element of the `images` array; non-dicts and dicts without `id` are skipped (as coco_rows)."""
        if not isinstance(img, dict) or "id" not in img:
            return
        iid = img["id"]
        row = self.n_rows
        self.n_rows += 1
        if type(iid) is int and _I64_MIN <= iid <= _I64_MAX:
            self._int_ids.append(iid)
            self._int_rows.append(row)
        else:
            self._other.append((row, iid))
        # The same rules, in the same order, as pipeline.sources.coco_rows (duplicates: see finish).
        name = coco_file_name(img)
        self._name_hash.append(hash(name))
        meta = {k: img[k] for k in ("width", "height", "file_name") if k in img}
        if "width" in img and "height" in img:
            meta[COCO_SIZE] = [img["width"], img["height"]]  # what the annotations were made on (decode checks it)
        uri, error = "", ""
        if not name:
            error = no_file_name(img)
        elif _may_escape(name) and _escapes(name):
            error = f"source: file_name {name!r} escapes the image root (absolute or '..')"
        else:
            uri = _join(self.images_root, _text(name))
            if uri != _join(self.images_root, name):  # not UTF-8: read by its own bytes
                meta[EXACT_URI] = _join(self.images_root, name)
        c = self._cols
        c["row"].append(row)
        c["id_text"].append(_text(f"{iid}"))
        c["id_repr"].append(repr(iid))
        c["uri"].append(uri)
        c["error"].append(error)
        c["meta"].append(self._dumps(meta))
        if len(c["row"]) >= _IMAGE_BATCH:
            self._flush()

    def _flush(self) -> None:
        if self._cols["row"]:
            self._writer.write_batch(pa.record_batch(self._cols, schema=_IMAGE_SPILL))
            self._cols = {name: [] for name in _IMAGE_SPILL.names}

    def finish(self, shard_images: int) -> _IdTable:
        """Close the spill and resolve ids: groups, duplicates, output order, cross-bucket copies."""
        self._flush()
        self._writer.close()
        n = self.n_rows
        # Temporaries are dropped as soon as possible: at 1.7 M images each one is 14 MB.
        ids = np.array(self._int_ids, dtype=np.int64)
        self._int_ids = array("q")
        order = np.argsort(ids, kind="stable")  # stable: within one id, the earliest row comes first
        s_ids = ids[order]
        del ids
        s_rows = np.array(self._int_rows, dtype=np.int64)[order]
        self._int_rows = array("q")
        del order
        first = np.ones(len(s_ids), dtype=bool)
        first[1:] = s_ids[1:] != s_ids[:-1]
        uniq_ids, uniq_gid = s_ids[first], s_rows[first]
        row_gid = np.full(n, -1, dtype=np.int64)
        row_gid[s_rows] = uniq_gid[np.cumsum(first) - 1]
        # dup row -> its id's text; for ints, equal values <=> equal str(id)
        dup_text = dict(zip(s_rows[~first].tolist(), map(str, s_ids[~first].tolist()), strict=True))
        del first

        # Output order: integer ids numerically, then the other ids by their text; ties by row.
        other = sorted(self._other, key=lambda ri: (f"{ri[1]}", ri[0]))
        rank = np.empty(n, dtype=np.int64)
        rank[s_rows] = np.arange(len(s_rows), dtype=np.int64)
        rank[np.array([r for r, _ in other], dtype=np.int64)] = np.arange(len(s_rows), n, dtype=np.int64)
        bucket_rows = max(_ROW_GROUP, -(-n // _MAX_OPEN_SPILLS))
        table = _IdTable(n, shard_images, bucket_rows, uniq_ids, uniq_gid, {}, row_gid, rank, {})

        # Other ids (strings, floats, big ints, ...): grouped by their text, as duplicates are.
        first_by_text: dict[str, int] = {}
        int_texts: dict[str, list[int]] = {}  # the rows of other ids that spell an int64 ("7")
        for row, iid in self._other:
            text = coco_id_text(iid)
            if text in first_by_text:
                dup_text[row] = text
            else:
                first_by_text[text] = row
            row_gid[row] = table.other_gid.setdefault(text, row)
            if _CANONICAL_INT.fullmatch(text) and _I64_MIN <= int(text) <= _I64_MAX:
                int_texts.setdefault(text, []).append(row)
        self._other = []
        # A string id "7" and an integer id 7 are one id: one group, named by its first row, and
        # every row after that one is a dup.
        for text, rows in int_texts.items():
            at = int(np.searchsorted(uniq_ids, int(text)))
            if at == len(uniq_ids) or uniq_ids[at] != int(text):
                continue
            lo, hi = np.searchsorted(s_ids, int(text), "left"), np.searchsorted(s_ids, int(text), "right")
            group = [*rows, *s_rows[lo:hi].tolist()]
            g = min(group)
            row_gid[group] = g
            uniq_gid[at] = table.other_gid[text] = g
            dup_text.update((r, text) for r in group if r != g)

        del s_ids, s_rows
        # Rows that share an earlier row's annotations (an equal id) but name another file: neither
        # can be lifted with them (sources._mixed_files). A hash collision would only miss a mixed pair.
        names = np.array(self._name_hash, dtype=np.int64)
        self._name_hash = array("q")
        shared = np.flatnonzero((row_gid >= 0) & (row_gid != np.arange(n)))
        mixed = shared[names[shared] != names[row_gid[shared]]]
        table.mixed_rows = set(mixed.tolist()) | set(row_gid[mixed].tolist())
        del names, shared, mixed
        # New ids "<text>#dup<N>" must not be ids of the JSON. They hold a '#', so only the texts of
        # the non-int64 ids (first_by_text: all of them, once each) can equal one.
        table.dup_rows = dup_numbers(dup_text, first_by_text)
        # A gid's annotations are spilled to the bucket of the gid's own row; a row of its group that
        # sits in another bucket (a duplicate at a bucket edge; 1.0 ranked after all integers) needs a copy.
        bucket_of_row = rank // bucket_rows
        away = np.flatnonzero((row_gid >= 0) & (bucket_of_row[np.maximum(row_gid, 0)] != bucket_of_row))
        extra: dict[int, set[int]] = {}
        for r in away.tolist():
            extra.setdefault(int(row_gid[r]), set()).add(int(bucket_of_row[r]))
        del bucket_of_row
        table.extra_buckets = {g: sorted(b) for g, b in extra.items()}
        self.ids = table
        return table

    def partition(self) -> None:
        """Split the file-order image spill into one spill per bucket (rows of a rank range)."""
        ids = self.ids
        writers: dict[int, pa.ipc.RecordBatchStreamWriter] = {}
        with pa.OSFile(self.spill_path, "rb") as f:
            for batch in pa.ipc.open_stream(f):
                buckets = ids.rank[batch.column(0).to_numpy()] // ids.bucket_rows
                for b, sel in _groups(buckets):
                    w = writers.get(b)
                    if w is None:
                        path = self.bucket_path(b)
                        w = writers[b] = pa.ipc.new_stream(pa.OSFile(path, "wb"), _IMAGE_SPILL, options=_SPILL_OPTIONS)
                    w.write_batch(batch.take(pa.array(sel)))
        for w in writers.values():
            w.close()
        os.unlink(self.spill_path)

    def bucket_path(self, bucket: int) -> str:
        return os.path.join(self.spill_dir, f"img-{bucket:05d}.arrow")

    def read_bucket(self, bucket: int) -> pa.Table:
        """The image records of one bucket, in output (rank) order."""
        path = self.bucket_path(bucket)
        with pa.OSFile(path, "rb") as f:
            table = pa.ipc.open_stream(f).read_all()
        os.unlink(path)
        order = np.argsort(self.ids.rank[table.column("row").to_numpy()], kind="stable")
        return table.take(pa.array(order)).combine_chunks()


def _groups(keys: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """``(key, indices)`` for each distinct value of ``keys`` (N,), indices in their original order."""
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]) if len(ks) else np.zeros(0, np.int64)
    ends = np.r_[starts[1:], len(order)]
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        yield int(ks[s]), order[s:e]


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
    """Appends each annotation (as JSON) to the spill of the bucket(s) holding the rows of its image.

    Spills are Arrow IPC streams of (gid, ann), one per bucket: at most ``_MAX_OPEN_SPILLS`` files.
    """

    def __init__(self, ids: _IdTable, spill_dir: str):
        self.ids = ids
        self.spill_dir = spill_dir
        self._writers: dict[int, pa.ipc.RecordBatchStreamWriter] = {}
        self.orphans = 0
        self._calls = 0
        self._extra_keys = np.array(sorted(ids.extra_buckets), dtype=np.int64)

    def spill_path(self, bucket: int) -> str:
        return os.path.join(self.spill_dir, f"ann-{bucket:05d}.arrow")

    def route(self, image_ids: list, jsons: list[str]) -> None:
        self._calls += 1
        if self._calls % 16 == 0:
            _release_arrow_memory()
        ids = self.ids
        gids = ids.lookup(image_ids)
        keep = np.flatnonzero(gids >= 0)
        self.orphans += len(gids) - len(keep)
        if not len(keep):
            return
        anns = pa.array(jsons, type=pa.string())
        gids_k = gids[keep]
        buckets = ids.rank[gids_k] // ids.bucket_rows
        if len(self._extra_keys):
            hit = np.flatnonzero(np.isin(gids_k, self._extra_keys)).tolist()
            if hit:
                more = [(i, b) for i in hit for b in ids.extra_buckets[int(gids_k[i])]]
                at = np.array([i for i, _ in more], dtype=np.int64)
                keep = np.concatenate([keep, keep[at]])
                gids_k = np.concatenate([gids_k, gids_k[at]])
                buckets = np.concatenate([buckets, np.array([b for _, b in more], dtype=np.int64)])
        for b, sel in _groups(buckets):  # file order within each bucket
            w = self._writers.get(b)
            if w is None:
                w = pa.ipc.new_stream(pa.OSFile(self.spill_path(b), "wb"), _ANN_SPILL, options=_SPILL_OPTIONS)
                self._writers[b] = w
            w.write_batch(pa.record_batch([pa.array(gids_k[sel]), anns.take(pa.array(keep[sel]))], schema=_ANN_SPILL))

    def close(self) -> None:
        for w in self._writers.values():
            w.close()
        self._writers = {}

    def read_bucket(self, bucket: int) -> _Bucket:
        """All annotations of one bucket, sorted by gid (file order within a gid); empty when none came."""
        path = self.spill_path(bucket)
        gids: list[np.ndarray] = []
        pieces: list[pa.Array] = []
        pending: list[pa.Array] = []
        pending_bytes = 0
        if os.path.exists(path):
            with pa.OSFile(path, "rb") as f:
                for batch in pa.ipc.open_stream(f):
                    gids.append(batch.column(0).to_numpy())
                    pending.append(batch.column(1))
                    pending_bytes += batch.column(1).nbytes
                    # Spill batches can be tiny; merge them into ~64 MB pieces as they are read, so
                    # the bucket is held once (not once as batches plus once merged).
                    if pending_bytes >= _PIECE_BYTES:
                        pieces.append(pa.concat_arrays(pending))
                        pending, pending_bytes = [], 0
            os.unlink(path)  # in memory now; free the disk as shards are written
        if pending:
            pieces.append(pa.concat_arrays(pending))
        gid = np.concatenate(gids) if gids else np.zeros(0, np.int64)
        order = np.argsort(gid, kind="stable")  # stable: each image's annotations stay in file order
        starts = np.cumsum([0] + [len(p) for p in pieces], dtype=np.int64)
        return _Bucket(gid[order], order, pieces, starts)


@dataclass
class _Bucket:
    """One bucket's annotations: ``pieces`` in spill order, and that order sorted by gid."""

    sorted_gid: np.ndarray  # (A,) int64, ascending
    order: np.ndarray  # (A,) int64: sorted position -> spill index
    pieces: list[pa.Array]  # string arrays whose concatenation is the spill, in order
    starts: np.ndarray  # (len(pieces) + 1,) int64: spill index where each piece starts

    def take(self, idx: np.ndarray) -> pa.Array:
        """The annotation JSON at spill indices ``idx`` (N,), in that order."""
        if not len(idx):
            return pa.array([], pa.string())
        if len(self.pieces) == 1:
            return self.pieces[0].take(pa.array(idx))
        which = np.searchsorted(self.starts, idx, "right") - 1
        parts, at = [], []
        for k, sel in _groups(which):
            parts.append(self.pieces[k].take(pa.array(idx[sel] - self.starts[k])))
            at.append(sel)
        back = np.empty(len(idx), dtype=np.int64)
        back[np.concatenate(at)] = np.arange(len(idx), dtype=np.int64)
        return pa.concat_arrays(parts).take(pa.array(back))

    def json_lists(self, gid: np.ndarray) -> tuple[pa.Array, np.ndarray]:
        """(N,) ``json.dumps`` of each gid's annotation list ("[]" for none), and (N,) their lengths."""
        lo = np.searchsorted(self.sorted_gid, gid, "left")
        hi = np.searchsorted(self.sorted_gid, gid, "right")
        lens = np.where(gid >= 0, hi - lo, 0)
        offsets = np.zeros(len(gid) + 1, dtype=np.int64)
        np.cumsum(lens, out=offsets[1:])
        pick = np.repeat(lo - offsets[:-1], lens) + np.arange(int(offsets[-1]), dtype=np.int64)
        lists = pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), self.take(self.order[pick]))
        # "[" + ", ".join(json.dumps(ann) ...) + "]" is exactly json.dumps(list_of_anns).
        return pc.binary_join_element_wise("[", pc.binary_join(lists, ", "), "]", ""), lens


# ----------------------------------------------------------------------------- shard assembly
class _ShardWriter:
    """Takes rows in output order and cuts them into ``shard-NNNNN.parquet`` files of S rows.

    A shard is written to local temp disk first (an in-memory sink would hold the whole
    compressed shard, twice while it grows) and handed to the root in one atomic write.
    """

    def __init__(self, root, shard_images: int, meter: _Progress, n_shards: int, spill_dir: str):
        self.root = root
        self.tmp_path = os.path.join(spill_dir, "shard.parquet")
        self.S = shard_images
        self.meter = meter
        self.n_shards = n_shards
        self.entries: list[dict] = []
        self._writer = None

    def write(self, table: pa.Table, n_anns: np.ndarray) -> None:
        """Append rows (ROW_SCHEMA); ``n_anns`` (N,) counts each row's annotations."""
        s = 0
        while s < table.num_rows:
            if self._writer is None:
                # Only `dataset` repeats; dictionary-encoding unique strings would waste memory and time.
                self._writer = pq.ParquetWriter(
                    self.tmp_path, ROW_SCHEMA, compression="zstd", use_dictionary=["dataset"]
                )
                self._stats = {
                    "rows": 0,
                    "annotations": 0,
                    "error_rows": 0,
                    "first_id": None,
                    "last_id": None,
                }
            k = min(self.S - self._stats["rows"], table.num_rows - s)
            part = table.slice(s, k)
            self._writer.write_table(part, row_group_size=_ROW_GROUP)
            st = self._stats
            st["rows"] += k
            st["annotations"] += int(n_anns[s : s + k].sum())
            st["error_rows"] += k - int(pc.sum(pc.equal(part.column("error"), "")).as_py() or 0)
            st["first_id"] = st["first_id"] or part.column("image_id")[0].as_py()
            st["last_id"] = part.column("image_id")[k - 1].as_py()
            s += k
            if st["rows"] == self.S:
                self._close()

    def finish(self) -> list[dict]:
        if self._writer is not None:
            self._close()
        return self.entries

    def _close(self) -> None:
        self._writer.close()
        self._writer = None
        with open(self.tmp_path, "rb") as f:
            data = f.read()
        os.unlink(self.tmp_path)
        name = f"shard-{len(self.entries):05d}.parquet"
        size = self.root.write_bytes_atomic(name, data)
        del data
        self.entries.append({"path": name, **self._stats, "bytes": size})
        _release_arrow_memory()
        self.meter.shard(len(self.entries), self.n_shards)


def _write_shards(root, images: _ImageTable, router: _AnnRouter, dataset: str, meter: _Progress) -> list[dict]:
    """Assemble every shard, one bucket (images + their annotations) in memory at a time."""
    ids = images.ids
    images.partition()
    out = _ShardWriter(root, ids.shard_images, meter, ids.n_shards, images.spill_dir)
    for b in range(ids.n_buckets):
        rows = images.read_bucket(b)
        anns = router.read_bucket(b)
        row_no = rows.column("row").to_numpy()
        image_id = pc.binary_join_element_wise(f"{dataset}/", rows.column("id_text"), "")
        uri, error = rows.column("uri"), rows.column("error")
        marked = ids.dup_rows.keys() | ids.mixed_rows
        dups = [i for i, r in enumerate(row_no.tolist()) if r in marked] if marked else []
        if dups:
            image_id, uri, error = image_id.to_pylist(), uri.to_pylist(), error.to_pylist()
            reprs, texts = rows.column("id_repr").to_pylist(), rows.column("id_text").to_pylist()
            for i in dups:
                r = int(row_no[i])
                if r in ids.dup_rows:
                    image_id[i] = f"{dataset}/{texts[i]}#dup{ids.dup_rows[r]}"
                if r in ids.mixed_rows:  # the same rules, in the same order, as coco_rows
                    error[i] = mixed_files_error(reprs[i])
                else:
                    error[i] = f"source: image id {reprs[i]} appears more than once in the COCO JSON"
                uri[i] = ""
            image_id, uri, error = (pa.array(c, pa.string()) for c in (image_id, uri, error))
        for s in range(0, rows.num_rows, _ROW_GROUP):
            k = min(_ROW_GROUP, rows.num_rows - s)
            gid = ids.row_gid[row_no[s : s + k]]
            annotations, n_anns = anns.json_lists(gid)
            table = pa.table(
                {
                    "image_id": image_id.slice(s, k),
                    "uri": uri.slice(s, k),
                    "dataset": pa.array([dataset] * k, pa.string()),
                    "annotations": annotations,
                    "meta": rows.column("meta").slice(s, k),
                    "error": error.slice(s, k),
                },
                schema=ROW_SCHEMA,
            )
            out.write(table, n_anns)
        del rows, anns
        _release_arrow_memory()
    return out.finish()


def _release_arrow_memory() -> None:
    """Hand freed Arrow buffers back to the OS (mimalloc/jemalloc keep them, so RSS would creep up)."""
    pa.default_memory_pool().release_unused()


# ----------------------------------------------------------------------------- progress


def _megabytes(done: int, total: int) -> str:
    """'N of M MB' (kB below 1 MB, one decimal below 10 MB): a small JSON read '0 of 0 MB' (QA)."""
    if total < 1e6:
        return f"{done / 1e3:,.0f} of {total / 1e3:,.0f} kB"
    digits = 1 if total < 10e6 else 0
    return f"{done / 1e6:,.{digits}f} of {total / 1e6:,.{digits}f} MB"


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
            f"read {_megabytes(self.bytes_read, self.total)}{pct}: {images:,} images, {annotations:,} annotations"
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
                f"({c['orphan_annotations']:,} orphan), {c['error_rows']:,} error rows, "
                f"{c['shards']:,} shards"
            )
