"""Sources: turn a config's `source:` into rows with stable image ids.

Every row has `image_id` (dataset name + COCO id or relative path; never a row position), `uri`,
`dataset`, `annotations` (the image's COCO annotations as JSON, "" when none), `meta` (JSON of
the manifest's extra columns: K, g_cam, depth file URLs and scales, ...) and `error` ("" when
fine). A row that is already known to be bad (a hostile file_name, a duplicated id) carries its
reason in `error` and flows to the commit log like any other failure.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import posixpath
import stat
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import PurePosixPath

import fsspec
import pyarrow as pa
from fsspec.implementations.local import LocalFileSystem

from pipeline.config import CocoSource, DecodeConfig, FolderSource, IndexSource, ManifestSource, Source
from pipeline.storage import (
    call_with_retries,
    host_not_found,
    is_store_error,
    one_retry_layer,
    own_copy,
    store_error_cause,
    store_fs,
    transient_store_error,
)

COCO_SIZE = "coco_wh"
"""Row meta key: [width, height] of the COCO `images` entry, the size its annotations were made
on; the decode stage checks the file against it (operators/stages/decode.py). Only COCO and
index rows carry it: a manifest's own `width`/`height` columns may mean anything."""

FILE_COLUMNS = ("depth", "depth_rel", "depth_metric")
"""Manifest columns that name files (fetched as `<name>_bytes` before the stages run); a run adds
the columns its depth stages read (file_columns)."""

DEPTH_STAGES = ("relative_depth", "metric_depth")
"""The stages whose `column` names a depth-like file (the `input` and `fake` backends read it)."""


def file_columns(cfg) -> tuple[str, ...]:
    """The columns of a run config's source rows that name files: FILE_COLUMNS and each depth
    stage's `column` (a second sensor's depth, or a degraded copy that `lift3d eval` scores). A
    column left out was neither resolved against the manifest's folder nor fetched, so its stage
    failed every row with "source row has no '<column>' file"."""
    named = [getattr(cfg.stages, n, None) for n in DEPTH_STAGES]
    return tuple(dict.fromkeys([*FILE_COLUMNS, *(st.column for st in named if st is not None and st.column)]))


JSON_COLUMNS = ("K", "K_alt", "g_cam", "boxes_3d")
"""Manifest columns holding a JSON value: a text cell (a CSV's, or a string in any format) is decoded;
one that is not valid JSON fails its row. Other columns stay as read; an `input` backend pointed at
one (`column: K_x1.1`) decodes its text cells itself."""

EXACT_URI = "exact_uri"
"""Meta key of a folder row whose file name is not valid UTF-8: the uri with the name's own bytes
(lone surrogates, as os.fsdecode gives them; JSON spells them as \\udcXX escapes). `uri` and
`image_id` spell those bytes as %XX, since Arrow strings must be UTF-8."""

ROW_SCHEMA = pa.schema(
    [
        ("image_id", pa.string()),
        ("uri", pa.string()),
        ("dataset", pa.string()),
        ("annotations", pa.string()),
        ("meta", pa.string()),
        ("error", pa.string()),
    ]
)


class SourceError(ValueError):
    """The source as a whole cannot be read (missing JSON, unreadable manifest)."""


def _missing(e: BaseException) -> bool:
    """Whether a failed read of a source file means it is not there: a FileNotFoundError, except one that
    fsspec's HTTP filesystem raised for a request that failed otherwise (a refused connection, a 503)."""
    if not isinstance(e, FileNotFoundError):
        return False
    cause = store_error_cause(e)
    return cause is e or getattr(cause, "status", None) in (404, 410)


def _unreadable(field: str, uri: str, e: BaseException) -> SourceError:
    """The error of a source file that exists (or may) but could not be read: a refused connection, a
    permission, a store that failed. It ended the run as a bare `ConnectionRefusedError: ...` (ftp://),
    or as "manifest not found" for an HTTP server that refused the connection (QA)."""
    cause = store_error_cause(e)
    return SourceError(f"{field}: cannot read {uri} ({type(cause).__name__}: {cause})")


@dataclass
class SourceRows:
    table: pa.Table
    categories: list[dict] = field(default_factory=list)
    orphan_annotations: int = 0  # COCO annotations whose image_id names no image
    notes: list[str] = field(default_factory=list)
    """What the user should know of the source that no row records (entries left out, say); the run
    prints each before it starts."""


def _join(base: str, rel: str) -> str:
    """Join a relative path/URL onto a base folder/URL; absolute paths and URLs pass through."""
    if "://" in rel or rel.startswith("/"):
        return rel
    if "://" in base:
        proto, rest = base.split("://", 1)
        return f"{proto}://{posixpath.join(rest, rel)}"
    return posixpath.join(base, rel)


def _text(name: str) -> str:
    """`name` as valid UTF-8 text: characters UTF-8 cannot encode (the lone surrogates that stand
    for a file name's undecodable bytes) become %XX escapes of their bytes; other names unchanged."""
    try:
        name.encode("utf-8")
        return name
    except UnicodeEncodeError:
        pass
    out = []
    for ch in name:
        if "\ud800" <= ch <= "\udfff":
            raw = ch.encode("utf-8", "surrogateescape" if "\udc80" <= ch <= "\udcff" else "surrogatepass")
            out.append("".join(f"%{b:02X}" for b in raw))
        else:
            out.append(ch)
    return "".join(out)


def _fs_path(uri: str, storage_options: dict | None, cache: dict | None = None):
    """The filesystem and path of `uri`, taken literally: a `::` in a file name is part of the name,
    not a URL chain (only a protocol spelled as a chain, e.g. `simplecache::s3://...`, is one)."""
    proto, sep, _ = uri.partition("://")
    if sep and "::" in proto:
        return store_fs(uri, storage_options)
    proto = proto if sep else "file"
    cls = fsspec.get_filesystem_class(proto)
    # A host-based protocol's filesystem is its host's (ftp://, sftp://, smb://): built from the protocol
    # alone, FTPFileSystem() lacked its host, a TypeError that ended the run as a bug (QA).
    from_url = cls._get_kwargs_from_urls(uri) if sep else {}
    key = (proto, repr(sorted(from_url.items())))
    fs = None if cache is None else cache.get(key)
    if fs is None:
        fs = one_retry_layer(cls(**{**from_url, **own_copy(storage_options)}))
        if cache is not None:
            cache[key] = fs
    return fs, fs._strip_protocol(uri)


def _open(uri: str, storage_options: dict | None, cache: dict | None = None):
    fs, path = _fs_path(uri, storage_options, cache)
    if isinstance(fs, LocalFileSystem):  # a manifest or COCO JSON that is a FIFO blocked the driver's read
        try:
            mode = os.stat(path).st_mode
        except OSError:
            mode = None  # missing: fs.open says so
        if mode is not None and not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):
            raise SourceError(f"source: {uri} is {_kind(mode)}, not a regular file: nothing reads it")
    return fs.open(path, "rb")


def _escapes(rel: str) -> bool:
    p = PurePosixPath(rel.replace("\\", "/"))
    return p.is_absolute() or "://" in rel or ".." in p.parts or rel.startswith("~")


def _table(rows: list[dict]) -> pa.Table:
    cols = {name: [r.get(name, "") or "" for r in rows] for name in ROW_SCHEMA.names}
    return pa.table(cols, schema=ROW_SCHEMA)


def default_dataset(src: Source) -> str | None:
    """The dataset name a folder, COCO or manifest source gives its image ids when `dataset` is not
    set (None for an index, whose ids come with it): the stem of its path as written."""
    path = {"folder": "path", "coco": "annotations", "manifest": "path"}.get(src.type)
    return _dataset_name(src.dataset, getattr(src, path)) if path else None


def _dataset_name(explicit: str | None, path: str) -> str:
    if explicit:
        return explicit
    stem = PurePosixPath(path.rstrip("/").split("://")[-1]).stem
    return stem or "data"


JSON_TYPE_WORDS = {"start_map": "an object", "string": "a string", "number": "a number", "boolean": "a boolean"}
"""A JSON value's type in words, by the ijson event that starts it (`lift3d index` reads events)."""


def _json_type(value) -> str:
    """A parsed JSON value's type in words, as JSON_TYPE_WORDS names it."""
    event = "boolean" if isinstance(value, bool) else {dict: "start_map", str: "string"}.get(type(value), "")
    if isinstance(value, int | float) and not isinstance(value, bool):
        event = "number"
    return JSON_TYPE_WORDS.get(event, "a value")


def _list_or_empty(value) -> list:
    """A JSON field that should be a list: itself, or [] when it is anything else (null, an object)."""
    return value if isinstance(value, list) else []


def dup_numbers(dups: dict[int, str], ids) -> dict[int, int]:
    """The N of each repeated id's new id ``<id>#dup<N>``: ``dups`` maps a row number to its id's
    text, ``ids`` holds the text of every id the source has. N is the row number, or the next number
    after it when that id is taken (by one of ``ids``, or by an earlier row's new id), so a new id
    never equals another row's id. Rows are numbered as the caller's ``#dup`` ids count them.
    """
    out: dict[int, int] = {}
    made: set[str] = set()
    for row in sorted(dups):
        text, n = dups[row], row
        while f"{text}#dup{n}" in ids or f"{text}#dup{n}" in made:
            n += 1
        made.add(f"{text}#dup{n}")
        out[row] = n
    return out


def name_endings(extensions: list[str]) -> tuple[str, ...]:
    """The lower-case name endings source.extensions stand for: one without a dot is an extension
    (`jpg` is `.jpg`: as written it matched `photo.xjpg` too); one with a dot is taken as written
    (`_rgb.png` picks one kind of frame). The config keeps them as written (its hash is unchanged)."""
    return tuple(e.lower() if "." in e else "." + e.lower() for e in extensions)


def folder_rows(src: FolderSource, storage_options: dict | None = None, output: str | None = None) -> SourceRows:
    """Every file of the folder with one of the extensions. output: the run's output root; when it lies
    inside the folder, its files are left out (with a note): they are the run's own scenes, which each
    rerun would otherwise lift again as new photos (`output: imgs/out` beside photos in `imgs`)."""
    fs, root = _fs_path(src.path, storage_options)
    if not fs.isdir(root):
        raise SourceError(f"source.path {src.path!r} is not a folder")
    exts = name_endings(src.extensions)
    dataset = _dataset_name(src.dataset, src.path)
    inner = _output_inside(src.path, fs, root, output, storage_options)
    base = root.rstrip("/") or "/"
    walk_notes: list[str] = []
    if isinstance(fs, LocalFileSystem):
        found, walk_notes = _local_files(root)
    else:
        found = fs.find(root)
    found = sorted(found)
    others = _roots_within(fs, base, [posixpath.relpath(f, base) for f in found])
    if "." in others:
        raise SourceError(
            f"source.path {src.path!r} is a lift3d output root (run.json, scenes/): its files are a run's outputs, "
            "not photos; give the folder of the images it was lifted from"
        )
    rows, n_inner, n_others, others_set = [], 0, 0, set(others)
    for full in found:
        if not full.lower().endswith(exts):
            continue
        rel = posixpath.relpath(full, base)
        if inner is not None and (rel + "/").startswith(inner + "/"):
            n_inner += 1
            continue
        if others and _under_any(rel, others_set):
            n_others += 1
            continue
        text = _text(rel)
        row = {"image_id": f"{dataset}/{text}", "uri": _join(src.path, text), "dataset": dataset}
        if text != rel:  # a name that is not UTF-8: read it by its own bytes
            row["meta"] = json.dumps({EXACT_URI: _join(src.path, rel)})
        rows.append(row)
    notes = walk_notes
    if inner is not None:
        notes.append(
            f"note: the output root {output} lies inside source.path {src.path}: its files are not lifted as photos"
            + (f" ({n_inner} left out)" if n_inner else "")
        )
    others = [r for r in others if inner is None or r != inner]
    if others:
        notes.append(
            f"note: source.path {src.path} holds lift3d output root(s) ({some_names(others)}): their files are not "
            f"lifted as photos ({n_others} left out)"
        )
    counts = Counter(r["image_id"] for r in rows)
    for r in rows:
        if r.get("meta") and counts[r["image_id"]] > 1:  # its %-escaped id is another file's id too
            r["image_id"] = _renamed_id(r["image_id"], json.loads(r["meta"])[EXACT_URI])
            r["error"] = _rename_error(r["uri"])
    return SourceRows(_table(rows), notes=notes)


def _renamed_id(iid: str, exact_uri: str) -> str:
    """The id of a file whose name is not UTF-8 and whose %XX id is another file's: the id and a hash of
    the name's own bytes."""
    return f"{iid}#{hashlib.sha256(exact_uri.encode('utf-8', 'surrogatepass')).hexdigest()[:8]}"


def _rename_error(uri: str) -> str:
    return (
        f"source: file name {uri!r} is not UTF-8 (%XX: its undecodable bytes) and its id would be another "
        "file's; rename it"
    )


def _local_files(root: str) -> tuple[list[str], list[str]]:
    """Every file under the local folder root (paths as reached, not resolved), and notes.

    Symlinked folders are followed (fsspec's find does not descend into them, so `train ->
    /mnt/disk/train` beside photos lost its images without a word), except a link into the folder's
    own tree or to a folder above it (its files would be lifted twice, under a second id, or the walk
    would never end) and a second link to a folder already walked: each of those is counted in a
    note. A subfolder that cannot be listed is skipped with a note. Anything that is not a folder
    (a file, a link to one, a dangling or looping link, a device) is listed as a file: reading it
    fails that image with its reason."""
    real_root = os.path.realpath(root)
    seen = {_dir_key(root)}
    files: list[str] = []
    skipped_links: list[str] = []
    unlisted: list[str] = []
    stack = [root]
    while stack:
        folder = stack.pop()
        try:
            with os.scandir(folder) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError as e:
            if folder == root:
                raise SourceError(f"source.path {root!r} cannot be listed ({e.strerror or e})") from None
            unlisted.append(folder)
            continue
        subfolders = []
        for e in entries:
            try:
                is_dir = e.is_dir()  # follows a link
            except OSError:  # a link that loops on itself: read as a file, which fails with the reason
                is_dir = False
            if not is_dir:
                files.append(e.path)
                continue
            if e.is_symlink():
                target = os.path.realpath(e.path)
                inside = target == real_root or target.startswith(real_root.rstrip("/") + "/")
                above = real_root.startswith(target.rstrip("/") + "/")
                if inside or above:
                    skipped_links.append(e.path)
                    continue
            try:
                key = _dir_key(e.path)
            except OSError:  # gone or unreadable since it was listed
                unlisted.append(e.path)
                continue
            if key in seen:  # a second link to a folder already walked
                skipped_links.append(e.path)
                continue
            seen.add(key)
            subfolders.append(e.path)
        stack.extend(reversed(subfolders))
    notes = []
    if skipped_links:
        rel = sorted(posixpath.relpath(p, root) for p in skipped_links)
        notes.append(
            f"note: {len(rel)} symlinked folder(s) under source.path not followed ({some_names(rel)}): each leads "
            "into the folder itself, to a folder above it, or to a folder already read, whose images would be lifted "
            "twice"
        )
    if unlisted:
        rel = sorted(posixpath.relpath(p, root) for p in unlisted)
        notes.append(
            f"note: {len(rel)} folder(s) under source.path could not be listed ({some_names(rel)}): their files are "
            "not lifted"
        )
    return files, notes


def some_names(names: list[str]) -> str:
    """The first three names, and how many more (for a message)."""
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def _dir_key(path: str) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_dev, st.st_ino


def _roots_within(fs, base: str, rels: list[str]) -> list[str]:
    """The folders (relative paths, "." for the folder itself) among the files rels (relative to base
    on fs) that are lift3d output roots: a lift3d run.json (a JSON object with `config_hash`) beside a
    `_commits/` or `scenes/` folder. Their depth.png files are a run's outputs, not photos (QA: a
    folder of photos holding another run's root lifted its 6 depth maps as pictures). Linear in the
    files: each run.json folder is looked up in the set of folders that hold those."""
    holders = set()
    for r in rels:
        for sub in ("/_commits/", "/scenes/"):
            at = ("/" + r).find(sub)
            if at >= 0:
                holders.add(r[: at - 1] if at else ".")
    out = []
    for r in rels:
        if posixpath.basename(r) != "run.json":
            continue
        head = posixpath.dirname(r) or "."
        if head in holders and _is_run_json(fs, posixpath.join(base, r)):
            out.append(head)
    return sorted(out)


def _under_any(rel: str, folders: set[str]) -> bool:
    """Whether the file rel lies in one of the folders (a set lookup per parent folder of rel)."""
    head = posixpath.dirname(rel)
    while head:
        if head in folders:
            return True
        head = posixpath.dirname(head)
    return False


def _is_run_json(fs, path: str) -> bool:
    try:
        doc = json.loads(fs.cat_file(path))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and "config_hash" in doc


def _output_inside(path: str, fs, root: str, output: str | None, storage_options: dict | None) -> str | None:
    """Where the output root lies inside the folder source `path` (`fs`, `root`: its filesystem and path), as a
    path relative to it; None when it lies elsewhere. Local paths are compared resolved (symlinks
    followed), object-store ones as written. SourceError when the output root is the
    folder itself: its photos and its scenes would be one tree."""
    if not output:
        return None
    out_fs, out_path = _fs_path(output, storage_options)
    if out_fs.protocol != fs.protocol:
        return None
    if isinstance(fs, LocalFileSystem):  # resolved: a symlinked spelling of either is the same folder
        root, out_path = os.path.realpath(root), os.path.realpath(out_path)
    rel = posixpath.relpath(out_path.rstrip("/") or "/", root.rstrip("/") or "/")
    if rel == ".":
        raise SourceError(
            f"output {output!r} is the folder source.path {path!r} itself: the run would lift its own scenes; "
            "choose an output root outside it (or a subfolder, which the source leaves out)"
        )
    return None if rel == ".." or rel.startswith("../") else rel


def results_file_hint(data: object) -> str:
    """What a COCO JSON without `images` is when it is a list of detections (the COCO results format:
    image_id, category_id, bbox, score), for its refusal: that file lists no images to lift (QA)."""
    first = data[0] if isinstance(data, list) and data else None
    if isinstance(first, dict) and "image_id" in first and ("score" in first or "bbox" in first):
        return (
            "; this is a list of detections (the COCO results format: image_id, bbox, score), which names no "
            "image files: give the instances JSON they were made on (and the detections as a manifest's annotations)"
        )
    return ""


def coco_rows(src: CocoSource, storage_options: dict | None = None) -> SourceRows:
    try:
        with _open(src.annotations, storage_options) as f:
            data = json.load(f)
    except FileNotFoundError as e:
        if not _missing(e):
            raise _unreadable("source.annotations", src.annotations, e) from None
        raise SourceError(f"source.annotations: file not found: {src.annotations}") from None
    except IsADirectoryError:
        raise SourceError(f"source.annotations: {src.annotations} is a folder, not a COCO JSON file") from None
    except json.JSONDecodeError as e:
        raise SourceError(f"source.annotations: not valid JSON ({e})") from None
    except UnicodeDecodeError as e:
        raise SourceError(f"source.annotations: not valid JSON (not UTF-8: {e})") from None
    except RecursionError:
        raise SourceError("source.annotations: the JSON nests too deeply to read") from None
    except OSError as e:
        raise _unreadable("source.annotations", src.annotations, e) from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise SourceError(f"source.annotations: a COCO JSON needs an `images` list{results_file_hint(data)}")
    dataset = _dataset_name(src.dataset, src.annotations)
    # A field that is not a list (null, a number, an object) holds nothing, as for `lift3d index`,
    # which streams only the items of top-level arrays.
    categories = check_categories(_list_or_empty(data.get("categories")), f"source.annotations ({src.annotations})")
    images = [img for img in data["images"] if isinstance(img, dict) and "id" in img]
    notes = _left_out_images(data["images"], src.annotations) if len(images) < len(data["images"]) else []
    texts = [coco_id_text(img["id"]) for img in images]  # what each row's image_id is made of
    known = set(texts)
    by_image: dict[str, list] = {}
    orphans, first_orphan, not_objects = 0, None, 0
    for n, ann in enumerate(_list_or_empty(data.get("annotations"))):
        if not isinstance(ann, dict):
            not_objects += 1
            continue
        key = coco_id_text(ann["image_id"]) if "image_id" in ann else None
        if key in known:
            by_image.setdefault(key, []).append(ann)
        else:
            orphans += 1
            first_orphan = (n, ann.get("image_id")) if first_orphan is None else first_orphan
    where = f"source.annotations ({src.annotations})"
    if orphans:
        n, iid = first_orphan
        notes.append(
            f"note: {where}: {orphans} annotation(s) name an image_id that no image has (the first: "
            f"annotations[{n}], image_id {repr(iid)[:80]}); they belong to no image and are not used"
        )
    if not_objects:
        notes.append(f"note: {where}: {not_objects} `annotations` entries are not objects and are not used")
    for key in ("annotations", "categories"):  # one of another type read as none, without a word (QA)
        if data.get(key) is not None and not isinstance(data[key], list):
            notes.append(
                f"note: {where}: its `{key}` is {_json_type(data[key])}, not a list: no {key} are read from it"
            )
    first_row: dict[str, int] = {}
    dups: dict[int, str] = {}
    for n, text in enumerate(texts):
        if text in first_row:
            dups[n] = text
        else:
            first_row[text] = n
    dup_number = dup_numbers(dups, first_row)
    mixed = _mixed_files(images, texts)
    rows = []
    for n, img in enumerate(images):
        iid = img["id"]
        row = {"image_id": f"{dataset}/{texts[n]}", "dataset": dataset}
        name = coco_file_name(img)
        meta = {k: img[k] for k in ("width", "height", "file_name") if k in img}
        if "width" in img and "height" in img:
            meta[COCO_SIZE] = [img["width"], img["height"]]  # what the annotations were made on (decode checks it)
        if n in dup_number:
            row["image_id"] = f"{dataset}/{texts[n]}#dup{dup_number[n]}"
            row["error"] = (
                mixed_files_error(repr(iid))
                if n in mixed
                else f"source: image id {iid!r} appears more than once in the COCO JSON"
            )
        elif n in mixed:
            row["error"] = mixed_files_error(repr(iid))
        elif not name:
            row["error"] = no_file_name(img)
        elif _escapes(name):
            row["error"] = f"source: file_name {name!r} escapes the image root (absolute or '..')"
        else:
            row["uri"] = _join(src.images, _text(name))
        if name and _text(name) != name and not _escapes(name):  # not UTF-8: read by its own bytes, as the index
            meta[EXACT_URI] = _join(src.images, name)
        row["annotations"] = json.dumps(by_image.get(texts[n], []))
        row["meta"] = json.dumps(meta, default=_json_cell)
        rows.append(row)
    return SourceRows(_table(rows), categories, orphans, notes)


def coco_id_text(value) -> str:
    """A COCO id as both readers compare it: its text, f"{value}" as UTF-8, which the row's image_id
    is made of. An annotation belongs to the image whose id it spells the same way, and two images
    entries whose ids spell the same are one id: 7 and "7" are one id, 7 and 7.0 two (a JSON whose
    ids mix types is read by the ids it writes; Python's equality had 1 == 1.0 and "7" != 7, so one
    picture got another's boxes, or an image lost its own)."""
    return _text(f"{value}")


def mixed_files_error(id_repr: str) -> str:
    """The row error of an image whose id (its repr) another images entry repeats with another file_name."""
    return (
        f"source: image id {id_repr} appears more than once in the COCO JSON with different file_names: which "
        "image its annotations belong to is unknown"
    )


def _mixed_files(images: list[dict], texts: list[str]) -> set[int]:
    """The rows (positions in images; texts: their coco_id_text) that are lifted under an id whose
    annotations other rows share: an id an earlier row has (7 after 7, or after "7") with another
    file_name. Annotations find their image by the id alone, so such a row would be lifted with the
    other image's objects (QA: a second entry of id 26 painted its annotation onto the first's
    picture). Repeats with the same file_name are one image listed twice: the first keeps its
    annotations."""
    first: dict[str, tuple[int, str]] = {}  # id text -> (its first row, its file name)
    out: set[int] = set()
    for n, (img, text) in enumerate(zip(images, texts, strict=True)):
        at, name = first.setdefault(text, (n, coco_file_name(img)))
        if at != n and name != coco_file_name(img):
            out.update((at, n))
    return out


def _left_out_images(entries: list, path: str) -> list[str]:
    """The note on the `images` entries that give no row (not an object, or no `id`): which and how many."""
    no_id = [n for n, e in enumerate(entries) if isinstance(e, dict) and "id" not in e]
    not_dict = [n for n, e in enumerate(entries) if not isinstance(e, dict)]
    where = f"source.annotations ({path})"
    return [left_out_images_note(where, len(entries), no_id[:3], len(no_id), not_dict[:3], len(not_dict))]


def left_out_images_note(
    where: str, n_entries: int, no_id: list[int], n_no_id: int, not_dict: list[int], n_not_dict: int
) -> str:
    """The note on `images` entries that give no image: n_no_id without an `id` (the first at the
    indices no_id), n_not_dict that are not objects (not_dict)."""

    def first(ns: list[int], n: int) -> str:
        return ", ".join(f"images[{k}]" for k in ns[:3]) + (", ..." if n > 3 else "")

    parts = [f"{n_no_id} without an `id` ({first(no_id, n_no_id)})"] if n_no_id else []
    parts += [f"{n_not_dict} not an object ({first(not_dict, n_not_dict)})"] if n_not_dict else []
    n = n_no_id + n_not_dict
    return f"note: {where}: {n} of its {n_entries} `images` entries give no image: " + "; ".join(parts)


def _read_manifest(path: str, storage_options: dict | None) -> list[dict]:
    try:
        with _open(path, storage_options) as f:
            raw = f.read()
    except FileNotFoundError as e:
        if not _missing(e):
            raise _unreadable("source.path", path, e) from None
        raise SourceError(f"source.path: manifest not found: {path}") from None
    except IsADirectoryError:
        hint = "for a folder of images: type folder"
        raise SourceError(f"source.path: {path} is a folder, not a manifest file ({hint})") from None
    except OSError as e:
        raise _unreadable("source.path", path, e) from None
    low = path.lower()
    if low.endswith(".parquet"):
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(io.BytesIO(raw))
        except (pa.ArrowException, OSError) as e:  # ArrowInvalid "Parquet magic bytes not found", ...
            raise SourceError(f"source.path: {path} is not a readable Parquet file ({e})") from None
        problem = _image_column_problem(table)
        if problem:
            raise SourceError(f"source.path: {path}: {problem}")
        return table.to_pylist()
    jsonl = not low.endswith((".csv", ".json"))
    try:
        text = raw.decode("utf-8-sig")  # a leading BOM (Excel's "CSV UTF-8") is not part of the header
    except UnicodeDecodeError as e:
        if not jsonl:
            line_no = e.object.count(b"\n", 0, e.start) + 1  # e.object: the bytes after a BOM (review)
            at = f"line {line_no}, byte {e.object[e.start]:#04x}: {e.reason}"
            raise SourceError(f"source.path: {path} is not UTF-8 text ({at})") from None
        # JSON Lines: each line is decoded as its own, and one that is not UTF-8 fails as its row does when
        # it is not JSON; one such byte refused the whole manifest, with its offset in bytes (QA).
        text = None
    if low.endswith(".csv"):
        return list(csv.DictReader(io.StringIO(text)))
    if low.endswith(".json"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise SourceError(f"source.path: {path} is not valid JSON ({e})") from None
        if not isinstance(data, list):
            raise SourceError(f"source.path: {path}: a .json manifest must be a list of rows")
        return data
    rows: list = []
    n_bad, first = 0, ""
    # Lines end at "\n" only: str.splitlines also splits at U+2028, U+0085 and others that JSON
    # strings may hold as they are (a caption's line separator cut its row in two).
    lines = text.split("\n") if text is not None else raw.removeprefix(b"\xef\xbb\xbf").split(b"\n")
    for n, line in enumerate(lines, 1):
        if isinstance(line, bytes):
            try:
                line = line.decode("utf-8")
            except UnicodeDecodeError as e:
                why = f"byte {e.object[e.start]:#04x}, the line's byte {e.start + 1}: {e.reason}"
                if n_bad == 0:
                    first = f"line {n} is not UTF-8 text ({why})"
                n_bad += 1
                shown = line.decode("utf-8", "backslashreplace").strip()[:80]
                rows.append(
                    _BadLine(
                        f"line {n}", f"source: line {n} of the manifest is not UTF-8 text ({why}): {shown!r}", "UTF-8"
                    )
                )
                continue
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                why = f"{e.msg} at column {e.colno}"  # the line's own column: e's "line 1" is the line itself
                if n_bad == 0:
                    first = f"line {n} is not valid JSON ({why})"
                n_bad += 1
                error = f"source: line {n} of the manifest is not valid JSON ({why}): {line.strip()[:80]!r}"
                rows.append(_BadLine(f"line {n}", error))
    if rows and n_bad == len(rows):  # not JSON Lines at all (a CSV named .jsonl): no row to record
        raise SourceError(f"source.path: {path}: {first}; none of its {n_bad} lines is a JSON row")
    return rows


@dataclass(frozen=True)
class _BadLine:
    """A JSON Lines manifest's line that does not parse: a failed row (`#row<n>`) with this error,
    as a row that is no object is; the other rows are lifted (a 10⁶-row manifest with one line cut
    short by a crashed writer was refused whole, QA)."""

    line: str  # "line 7"
    error: str
    not_what: str = "valid JSON"  # what the line is not: "valid JSON", or "UTF-8" (text)


def _json_cell(v: object):
    """Extra manifest columns that JSON has no type for, as Parquet gives them: dates and times as
    ISO text, decimals as numbers, numpy scalars and arrays as their values. Binary cells (bytes)
    are not carried (null): the rows travel through every stage, and no stage reads them."""
    import datetime
    import decimal

    if isinstance(v, (datetime.datetime, datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, datetime.timedelta):
        return v.total_seconds()
    if isinstance(v, decimal.Decimal):
        return float(v)
    if isinstance(v, (bytes, bytearray, memoryview)):
        return None
    if hasattr(v, "tolist"):  # numpy scalars and arrays
        return v.tolist()
    return str(v)


def manifest_rows(
    src: ManifestSource, storage_options: dict | None = None, file_columns: Sequence[str] = FILE_COLUMNS
) -> SourceRows:
    """The rows of a manifest; values of file_columns that are relative paths are taken relative
    to the manifest's folder."""
    base = posixpath.dirname(src.path) if "://" in src.path else str(PurePosixPath(src.path).parent)
    dataset = _dataset_name(src.dataset, src.path)
    recs = _read_manifest(src.path, storage_options)
    # Each row's id: its own, or `<dataset>/#row<n>` for a row without an image. A repeated id (or a
    # `#row` id that a real row uses) becomes `<id>#dup<N>`, N chosen so no row's id is reused.
    has_image = [_has_image(rec) for rec in recs]
    ids: list[str | None] = []
    bad_ids: dict[int, str] = {}
    for n, (rec, has) in enumerate(zip(recs, has_image, strict=True)):
        own = rec.get("image_id") if isinstance(rec, dict) else None
        if own is not None and own != "" and (isinstance(own, bool) or not isinstance(own, str | int)):
            # A list or mapping became its Python repr as the id (`[1, 2]` -> a folder `_1__2_-...`, QA):
            # the row fails as `<dataset>/#row<n>`, as other broken rows do (under its path's id it took a
            # `#dup` suffix where that id was taken, which read as a repeated id, QA).
            bad_ids[n] = f"source: image_id must be text or an integer, got {json.dumps(own, default=str)[:80]}"
            ids.append(None)
            continue
        if has:
            # An id 0 is an id (frames numbered from 0: the first took its path's id, `own or ...`, QA).
            ids.append(_text(str(own if own is not None and own != "" else f"{dataset}/{rec['image']}")))
        else:  # failed under its own id where it names one (QA: `bad7` was recorded as `#row14`)
            named = isinstance(own, str | int) and not isinstance(own, bool) and str(own) != ""
            ids.append(_text(str(own)) if named else None)
    real = {iid for iid in ids if iid is not None}
    first: set[str] = set()
    dups: dict[int, str] = {}
    # An id made of a path that is not UTF-8 (%XX) may be another file's id: that row asks for a rename,
    # as the folder source's does (it failed as the other's duplicate, QA).
    escaped = {
        n
        for n, rec in enumerate(recs)
        if has_image[n] and rec.get("image_id") in (None, "") and _text(rec["image"]) != rec["image"]
    }
    renamed: set[int] = set()
    claimed: dict[str, int] = {}  # id -> the row that holds it
    # Rows with an image claim their ids first, and of those the ones whose own id is usable: a broken
    # row naming the same id takes the #dup (QA: a row with image_id 1.5 took its path's id, and the
    # good row of the same image after it failed as its duplicate).
    order = sorted(range(len(ids)), key=lambda n: (not has_image[n], n in escaped))
    for n in order:
        iid = ids[n]
        if iid is None:
            if f"{dataset}/#row{n}" in real:
                dups[n] = f"{dataset}/#row{n}"
            continue
        if iid in first and n in escaped and recs[claimed[iid]]["image"] != recs[n]["image"]:
            # another file's id (the same file twice is a repeat: #dup): named by a hash of its name
            iid = ids[n] = _renamed_id(iid, _join(base, recs[n]["image"]))
            renamed.add(n)
        if iid in first:
            dups[n] = iid
        else:
            first.add(iid)
            claimed[iid] = n
    dup_number = dup_numbers(dups, real)
    rows = []
    for n, rec in enumerate(recs):
        if not has_image[n]:
            iid = f"{dataset}/#row{n}" if ids[n] is None else ids[n]
            iid += f"#dup{dup_number[n]}" if n in dup_number else ""
            if isinstance(rec, _BadLine):
                error = rec.error
            else:
                error = bad_ids.get(n) or _image_problem(rec.get("image") if isinstance(rec, dict) else None)
            rows.append({"image_id": iid, "dataset": dataset, "error": error})
            continue
        image = rec["image"]
        iid = f"{dataset}/#row{n}" if ids[n] is None else ids[n]
        row = {"image_id": iid, "dataset": dataset, "uri": _join(base, _text(image))}
        if n in bad_ids:
            row["error"] = bad_ids[n]
        if n in dup_number:
            row["image_id"] = f"{iid}#dup{dup_number[n]}"
            row["error"] = row.get("error") or f"source: image_id {iid!r} appears more than once"
        if n in renamed and n not in dup_number:  # a repeat of a renamed file says it is a repeat
            row["error"] = _rename_error(row["uri"])
        meta = {}
        if row["uri"] != _join(base, image):  # not UTF-8 (as the folder source): read by its own bytes
            meta[EXACT_URI] = _join(base, image)
        for k, v in rec.items():
            if k in ("image", "image_id", "annotations") or v is None or v == "":
                continue
            if isinstance(v, str) and k in JSON_COLUMNS:
                try:
                    v = json.loads(v)
                except json.JSONDecodeError as e:
                    row["error"] = row.get("error") or f"source: column `{k}` is not valid JSON ({e}): {v[:80]!r}"
                    continue
            meta[k] = _join(base, v) if k in file_columns and isinstance(v, str) else v
        anns, problem = _manifest_annotations(rec.get("annotations"))
        row["annotations"] = anns
        if problem:
            row["error"] = row.get("error") or f"source: column `annotations` {problem}"
        row["meta"] = json.dumps(meta, default=_json_cell)
        rows.append(row)
    return SourceRows(
        _table(rows), manifest_categories(src, storage_options), notes=_bad_line_notes(src.path, recs, rows)
    )


def _bad_line_notes(path: str, recs: list, rows: list[dict]) -> list[str]:
    """The note a run and `lift3d validate` print for a manifest's lines that are no JSON (their rows fail)."""
    bad = [rows[n]["image_id"] for n, rec in enumerate(recs) if isinstance(rec, _BadLine)]
    if not bad:
        return []
    lines = [rec.line for rec in recs if isinstance(rec, _BadLine)]
    more = f", … ({len(bad) - 3} more)" if len(bad) > 3 else ""
    verb = "is" if len(bad) == 1 else "are"
    what = " or ".join(sorted({rec.not_what for rec in recs if isinstance(rec, _BadLine)}, reverse=True))
    return [
        f"note: source.path {path!r}: {len(bad)} of its {len(recs)} rows {verb} not {what} "
        f"({', '.join(lines[:3])}{more}); each fails as its own row ({', '.join(bad[:3])}{more}), the others are lifted"
    ]


def manifest_categories(src: ManifestSource, storage_options: dict | None = None) -> list[dict]:
    """The category table a manifest source names (`categories:`), checked; [] without one."""
    if not src.categories:
        return []
    try:
        with _open(src.categories, storage_options) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        cause = store_error_cause(e) if isinstance(e, OSError) else e
        raise SourceError(
            f"source.categories: cannot read {src.categories!r} ({type(cause).__name__}: {cause})"
        ) from None
    where = f"source.categories ({src.categories})"
    # A table the file does not hold was read as none: the run then asked to "set `source.categories`",
    # which was set (QA).
    if isinstance(data, dict) and "categories" not in data:
        raise SourceError(f"{where}: no `categories` list in it (its keys: {', '.join(map(str, data))[:200]})")
    items = data["categories"] if isinstance(data, dict) else data
    categories = check_categories(items, where)
    if not categories:
        what = f"none of its {len(items)} entries is an object with an `id`" if items else "the list is empty"
        raise SourceError(f"{where}: no categories ({what})")
    return categories


def _has_image(rec) -> bool:
    return isinstance(rec, dict) and isinstance(rec.get("image"), str) and bool(rec["image"])


def coco_file_name(img: dict) -> str:
    """A COCO images entry's file_name, "" when it has none that is text (null read as the file `None`)."""
    name = img.get("file_name")
    return name if isinstance(name, str) else ""


def no_file_name(img: dict) -> str:
    """The row error of a COCO images entry whose coco_file_name is empty."""
    name = img.get("file_name")
    if name is None or name == "":
        return "source: image has no file_name"
    return f"source: file_name must be text, got {json.dumps(name, default=str)[:80]}"


def _image_problem(value) -> str:
    """The error of a manifest row whose `image` is no path: missing, or not a string."""
    if not value:
        return "source: row has no `image`"
    if isinstance(value, (bytes, bytearray, memoryview)):
        got = "bytes"
    elif isinstance(value, dict):
        got = f"an object with keys {', '.join(map(str, value))[:80]}"  # {bytes, path}: a Hugging Face image
    else:
        got = type(value).__name__
    return f"source: `image` must be a path or URL string; got {got} (lift3d reads images from files)"


def _image_column_problem(table: pa.Table) -> str:
    """Why a Parquet manifest's `image` column as a whole holds no paths ("" if it may): inline image
    data, as a Hugging Face dataset stores images ({bytes, path} structs) or raw bytes."""
    if "image" not in table.column_names:
        return ""
    t = table.schema.field("image").type
    inline = pa.types.is_binary(t) or pa.types.is_large_binary(t) or pa.types.is_fixed_size_binary(t)
    if not inline and not pa.types.is_struct(t):
        return ""
    held = "image bytes" if inline else "image data (Hugging Face datasets store images as {bytes, path})"
    return (
        f"its column `image` is {t}: {held}, not paths. lift3d reads images from files: write each image "
        "to a file and put its path or URL in `image`"
    )


class _NotJson(TypeError):
    """An annotation value that cannot go into the row's JSON; the message is the row's reason."""


def _annotation_value(v: object):
    """An annotation value JSON has no type for, as Parquet gives them: bytes that are ASCII text
    (compressed RLE counts, which pycocotools.mask.encode returns as bytes) as that text; other
    bytes fail the row; dates, decimals and numpy values as _json_cell carries them."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        try:
            return bytes(v).decode("ascii")
        except UnicodeDecodeError:
            raise _NotJson(
                f"holds bytes that are not ASCII text ({bytes(v)[:40]!r}); compressed RLE `counts` are ASCII"
            ) from None
    return _json_cell(v)


def _manifest_annotations(value) -> tuple[str, str]:
    """A manifest row's `annotations` cell as the row's JSON text, and what is wrong with it ("" if
    nothing): a JSON list (or its text), or empty/None for an image without annotations."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return "[]", ""
    if isinstance(value, str):
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError as e:
            return "", f"is not valid JSON ({e}): {value[:80]!r}"
    else:
        parsed = value
    if not isinstance(parsed, list):
        return "", f"must be a JSON list of COCO annotations, got {type(parsed).__name__}"
    if isinstance(value, str) and _text(value) == value:
        return value, ""
    try:  # a list from Parquet or JSON, or a text with lone surrogates (Arrow strings are UTF-8): as JSON
        return json.dumps(parsed, default=_annotation_value), ""
    except _NotJson as e:
        return "", str(e)


def _is_int_id(value) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, int):
        return True
    if isinstance(value, float):
        return value.is_integer()
    if isinstance(value, str):
        try:
            int(value)
        except ValueError:
            return False
        return True
    return False


def check_categories(items, where: str) -> list[dict]:
    """The category dicts of `items` (those with an `id`); SourceError naming the first entry whose
    id is not an integer (annotations refer to categories by integer `category_id`)."""
    if not isinstance(items, list):
        raise SourceError(f"{where}: `categories` must be a list, got {type(items).__name__}")
    categories = []
    first: dict[int, int] = {}
    for n, c in enumerate(items):
        if not isinstance(c, dict) or "id" not in c:
            continue
        if not _is_int_id(c["id"]):
            raise SourceError(
                f"{where}: categories[{n}] {json.dumps(c, default=str)[:200]} has id {c['id']!r}; "
                "category ids must be integers"
            )
        cid = int(c["id"])  # an integral float or an integer's text, as _is_int_id accepts
        if cid in first:  # which name would the points of that id get?
            raise SourceError(f"{where}: categories[{n}] repeats the id {cid} of categories[{first[cid]}]")
        first[cid] = n
        categories.append(c)
    return categories


def load_source(
    src, storage_options: dict | None = None, output: str | None = None, file_columns: Sequence[str] = FILE_COLUMNS
) -> SourceRows:
    """Rows for any configured source. output: the run's output root, which a folder source leaves
    out; file_columns: a manifest's columns that name files (file_columns())."""
    if isinstance(src, FolderSource):
        return folder_rows(src, storage_options, output)
    if isinstance(src, CocoSource):
        return coco_rows(src, storage_options)
    if isinstance(src, ManifestSource):
        return manifest_rows(src, storage_options, file_columns)
    if isinstance(src, IndexSource):
        from pipeline.coco_index import index_rows

        return index_rows(src.path, storage_options)
    raise SourceError(f"unsupported source type {type(src).__name__}")


BYTES_PER_PIXEL = 8
"""The most bytes a pixel of a real image or depth file takes, stored uncompressed: four channels of
16 bits (an RGBA 16-bit TIFF), or a float64 depth map. Compressed photos take far less (a 100 MP
JPEG: ~30 MB)."""

HEADER_BYTES = 16 << 20
"""Room for what a file holds besides its pixels (EXIF, ICC profiles, XMP, a thumbnail)."""


def max_file_bytes(max_pixels: int) -> int:
    """The size cap of one fetched file: an image of `decode.max_pixels` pixels stored uncompressed at
    BYTES_PER_PIXEL, plus HEADER_BYTES (about 779 MiB at the default 100 MP). A larger file cannot be an
    image decode accepts; it is refused before it is read, so that a symlink to /dev/zero or a
    runaway file does not read until memory runs out."""
    return max_pixels * BYTES_PER_PIXEL + HEADER_BYTES


DEFAULT_MAX_FILE_BYTES = max_file_bytes(DecodeConfig.model_fields["max_pixels"].default)


class Unreadable(OSError):
    """A file fetch will not read: not a regular file, or over the size cap. Its message is the reason."""


def probe_images(table: pa.Table, storage_options: dict | None, n: int = 5) -> tuple[list[str], list[str]]:
    """(the URLs probed, those of them not there) for the first n rows that name an object-store or
    web image without an error of their own. A PermissionError or a store's refusal (credentials) is
    raised as it is; anything else unknown about a probe (the store slow, a quirk) leaves it out."""
    probed: list[str] = []
    missing: list[str] = []
    errors, uris = table["error"].to_pylist(), table["uri"].to_pylist()
    for uri, err in zip(uris, errors, strict=True):
        if len(probed) >= n:
            break
        if err or not uri or "://" not in uri or uri.startswith("file://"):
            continue
        try:
            fs, path = _fs_path(uri, storage_options)
            fs.info(path)
        except FileNotFoundError:
            missing.append(uri)
        except PermissionError:
            raise
        except Exception as e:  # noqa: BLE001 - a refusal of credentials is the run's to say; the rest is no verdict
            if is_store_error(e) and not transient_store_error(e):
                raise
            continue
        probed.append(uri)
    return probed, missing


def fetch_batch(
    batch: dict,
    storage_options: dict | None = None,
    base_dir: str | None = None,
    max_bytes: int = DEFAULT_MAX_FILE_BYTES,
    retry_s: float = 0.0,
    file_columns: Sequence[str] = FILE_COLUMNS,
) -> dict:
    """Read each row's image (and the files its meta names in file_columns) into `*_bytes` columns.

    A missing or unreadable file becomes the row's error; the batch goes on. base_dir: where a
    relative local path is read from (the driver's working directory; an index built with a
    relative `--images` holds such paths, and the workers' working directory is not the driver's).
    max_bytes: the most one file may hold (max_file_bytes of the run's decode.max_pixels); a local
    file that is not a regular file (a FIFO, a device, a socket) fails its row unread. retry_s: how
    long an object-store read is retried while the store is unreachable or busy (storage.call_with_retries);
    once one read used it all up, the rest of the batch is not retried (each would wait as long).
    """
    import numpy as np

    n = len(batch["image_id"])
    errors = np.array([e or "" for e in batch["error"]], dtype=object)
    image_bytes = np.empty(n, dtype=object)
    extra = {c: np.empty(n, dtype=object) for c in file_columns}
    filesystems: dict = {}  # one filesystem per protocol for the whole batch
    retry = [retry_s]

    def read(uri: str) -> bytes:
        try:
            return _read(uri, storage_options, filesystems, base_dir, max_bytes, retry[0])
        except Exception as e:
            if transient_store_error(e):
                retry[0] = 0.0  # the store stayed away: the batch's other files fail at once
            raise

    for i in range(n):
        image_bytes[i] = b""
        for c in file_columns:
            extra[c][i] = b""
        if errors[i]:
            continue
        meta = json.loads(batch["meta"][i]) if batch["meta"][i] else {}
        uri = str(batch["uri"][i])
        exact = meta.get(EXACT_URI)
        if isinstance(exact, str) and _text(exact) == uri:
            uri = exact
        what = ""  # which of the row's files: the image, else the column naming it (a depth map)
        try:
            image_bytes[i] = read(uri)
            for c in file_columns:
                if isinstance(meta.get(c), str):
                    uri, what = meta[c], c
                    extra[c][i] = read(uri)
        except Unreadable as e:
            errors[i] = f"fetch: {what + ': ' if what else ''}{e}"
        except Exception as e:  # noqa: BLE001 - a store that stayed away, else the image's own fault (_fetch_error)
            if not transient_store_error(e):
                errors[i] = _fetch_error(e, uri, what)
            else:
                # Not the image's fault: `unexpected` (stages.base.is_unexpected) counts it in the run's
                # error streak, so a store gone for good stops the run instead of failing every image.
                cause = store_error_cause(e)
                first = (str(cause).strip().splitlines() or [""])[0][:200]
                errors[i] = (
                    f"fetch: unexpected store outage: {uri}: {type(cause).__name__}: {first} "
                    "(unreachable or busy beyond ray.storage_retry_s)"
                )
        errors[i] = _text(errors[i])  # a file name in the message may hold undecodable bytes
    batch["error"] = errors
    batch["image_bytes"] = image_bytes
    for c, v in extra.items():
        batch[f"{c}_bytes"] = v
    return batch


def _fetch_error(e: Exception, uri: str, what: str = "") -> str:
    """The row error of a file that could not be read for its own reasons (any exception: a
    filesystem's odd failure on one file must not end the batch). what: the column naming the file
    when it is not the image (`fetch: missing depth file ...`: it read as the image's)."""
    file = f"{what} file" if what else "file"
    if host_not_found(e):  # a dead link of a per-image URL list (the URL makes all of them one kind)
        return f"fetch: host not found: {uri}"
    if isinstance(e, FileNotFoundError):  # the URL as the row names it: the filesystem's name drops the scheme
        return f"fetch: missing {file} {uri}"
    if isinstance(e, PermissionError | IsADirectoryError):
        return f"fetch: unreadable {file} {uri} ({type(e).__name__})"
    if isinstance(e, OSError):
        return f"fetch: cannot read {file} ({type(e).__name__}: {e})"
    return f"fetch: cannot read {what + ' ' if what else ''}{uri} ({type(e).__name__}: {e})"


_NOT_REGULAR = {
    stat.S_IFIFO: "a FIFO",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFSOCK: "a socket",
    stat.S_IFDIR: "a folder",
}


def _kind(mode: int) -> str:
    """What a file that is not a regular one is ("a FIFO"), from its st_mode."""
    return _NOT_REGULAR.get(stat.S_IFMT(mode), "an unknown kind of file")


def _read(
    uri: str,
    storage_options: dict | None,
    cache: dict | None = None,
    base_dir: str | None = None,
    max_bytes: int = DEFAULT_MAX_FILE_BYTES,
    retry_s: float = 0.0,
) -> bytes:
    if base_dir and "://" not in uri and not uri.startswith(("/", "~")):
        uri = posixpath.join(base_dir, uri)
    fs, path = _fs_path(uri, storage_options, cache)
    if isinstance(fs, LocalFileSystem):
        return _read_local(uri, path, max_bytes)

    def remote() -> bytes:
        with fs.open(path, "rb") as f:
            size = getattr(f, "size", None)
            if isinstance(size, int) and size > max_bytes:
                raise Unreadable(_too_large(uri, size, max_bytes))
            return f.read(max_bytes + 1)

    data = call_with_retries(remote, uri, retry_s)
    if len(data) > max_bytes:
        raise Unreadable(_too_large(uri, None, max_bytes))
    return data


def _read_local(uri: str, path: str, max_bytes: int) -> bytes:
    """A local file's bytes, if it is a regular file of at most max_bytes. Opening a FIFO the plain way
    waits for a writer, for ever (a FIFO named x.jpg stalled the run); O_NONBLOCK opens it at once, and
    fstat then tells what was opened (a symlink followed), before anything is read."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        if os.path.islink(path):  # there, but what it points at is not: "missing file" sent users looking for it
            raise Unreadable(f"broken symlink {uri} (to {os.readlink(path)}, which does not exist)") from None
        raise
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise Unreadable(f"unreadable file {uri} ({_kind(st.st_mode)}, not a regular file)")
        if st.st_size > max_bytes:
            raise Unreadable(_too_large(uri, st.st_size, max_bytes))
        # The size it has: read(n) allocates n bytes at once, and n = max_bytes (about 779 MiB) failed every
        # image under an address-space limit. A file grown since is read on, still bounded.
        data = f.read(st.st_size + 1)
        while len(data) > st.st_size and len(data) <= max_bytes and (more := f.read(1 << 20)):
            data += more
    if len(data) > max_bytes:
        raise Unreadable(_too_large(uri, None, max_bytes))
    return data


def _too_large(uri: str, size: int | None, max_bytes: int) -> str:
    held = f"{size:,} bytes" if size is not None else "more"
    return (
        f"file {uri} is too large to be an image: {held}, over the {max_bytes:,} bytes a file may hold "
        f"(decode.max_pixels × {BYTES_PER_PIXEL} bytes + {HEADER_BYTES >> 20} MiB; raise decode.max_pixels "
        "if it is a real image)"
    )
