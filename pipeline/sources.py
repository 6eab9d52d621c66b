"""Sources: turn a config's `source:` into rows with stable image ids.

Every row has `image_id` (dataset name + COCO id or relative path; never a row position), `uri`,
`dataset`, `annotations` (the image's COCO annotations as JSON, "" when none), `meta` (JSON of
the manifest's extra columns: K, g_cam, depth file URLs and scales, ...) and `error` ("" when
fine). A row that is already known to be bad (a hostile file_name, a duplicated id) carries its
reason in `error` and flows to the commit log like any other failure.
"""

from __future__ import annotations

import csv
import io
import json
import posixpath
from dataclasses import dataclass, field
from pathlib import PurePosixPath

import fsspec
import pyarrow as pa

from pipeline.config import CocoSource, FolderSource, IndexSource, ManifestSource

FILE_COLUMNS = ("depth", "depth_rel", "depth_metric")
"""Manifest columns that name files (fetched as `<name>_bytes` before the stages run)."""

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


@dataclass
class SourceRows:
    table: pa.Table
    categories: list[dict] = field(default_factory=list)


def _join(base: str, rel: str) -> str:
    """Join a relative path/URL onto a base folder/URL; absolute paths and URLs pass through."""
    if "://" in rel or rel.startswith("/"):
        return rel
    if "://" in base:
        proto, rest = base.split("://", 1)
        return f"{proto}://{posixpath.join(rest, rel)}"
    return posixpath.join(base, rel)


def _escapes(rel: str) -> bool:
    p = PurePosixPath(rel.replace("\\", "/"))
    return p.is_absolute() or "://" in rel or ".." in p.parts or rel.startswith("~")


def _table(rows: list[dict]) -> pa.Table:
    cols = {name: [r.get(name, "") or "" for r in rows] for name in ROW_SCHEMA.names}
    return pa.table(cols, schema=ROW_SCHEMA)


def _dataset_name(explicit: str | None, path: str) -> str:
    if explicit:
        return explicit
    stem = PurePosixPath(path.rstrip("/").split("://")[-1]).stem
    return stem or "data"


def folder_rows(src: FolderSource, storage_options: dict | None = None) -> SourceRows:
    fs, root = fsspec.core.url_to_fs(src.path, **(storage_options or {}))
    if not fs.isdir(root):
        raise SourceError(f"source.path {src.path!r} is not a folder")
    exts = tuple(e.lower() for e in src.extensions)
    dataset = _dataset_name(src.dataset, src.path)
    rows = []
    for full in sorted(fs.find(root)):
        if not full.lower().endswith(exts):
            continue
        rel = posixpath.relpath(full, root.rstrip("/") or "/")
        rows.append({"image_id": f"{dataset}/{rel}", "uri": _join(src.path, rel), "dataset": dataset})
    return SourceRows(_table(rows))


def coco_rows(src: CocoSource, storage_options: dict | None = None) -> SourceRows:
    try:
        with fsspec.open(src.annotations, "rb", **(storage_options or {})) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise SourceError(f"source.annotations: file not found: {src.annotations}") from None
    except json.JSONDecodeError as e:
        raise SourceError(f"source.annotations: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise SourceError("source.annotations: a COCO JSON needs an `images` list")
    dataset = _dataset_name(src.dataset, src.annotations)
    categories = check_categories(data.get("categories", []) or [], f"source.annotations ({src.annotations})")
    by_image: dict = {}
    orphans = 0
    image_ids = {img["id"] for img in data["images"] if isinstance(img, dict) and "id" in img}
    for ann in data.get("annotations", []) or []:
        if not isinstance(ann, dict):
            continue
        iid = ann.get("image_id")
        if iid in image_ids:
            by_image.setdefault(iid, []).append(ann)
        else:
            orphans += 1
    rows, seen = [], set()
    for img in data["images"]:
        if not isinstance(img, dict) or "id" not in img:
            continue
        iid = img["id"]
        row = {"image_id": f"{dataset}/{iid}", "dataset": dataset}
        name = str(img.get("file_name", ""))
        meta = {k: img[k] for k in ("width", "height", "file_name") if k in img}
        if row["image_id"] in seen:
            row["image_id"] = f"{dataset}/{iid}#dup{len(seen)}"
            row["error"] = f"source: image id {iid!r} appears more than once in the COCO JSON"
        elif not name:
            row["error"] = "source: image has no file_name"
        elif _escapes(name):
            row["error"] = f"source: file_name {name!r} escapes the image root (absolute or '..')"
        else:
            row["uri"] = _join(src.images, name)
        seen.add(row["image_id"])
        row["annotations"] = json.dumps(by_image.get(iid, []))
        row["meta"] = json.dumps(meta)
        rows.append(row)
    out = SourceRows(_table(rows), categories)
    out.orphan_annotations = orphans  # type: ignore[attr-defined]
    return out


def _read_manifest(path: str, storage_options: dict | None) -> list[dict]:
    try:
        with fsspec.open(path, "rb", **(storage_options or {})) as f:
            raw = f.read()
    except FileNotFoundError:
        raise SourceError(f"source.path: manifest not found: {path}") from None
    low = path.lower()
    if low.endswith(".parquet"):
        import pyarrow.parquet as pq

        return pq.read_table(io.BytesIO(raw)).to_pylist()
    text = raw.decode("utf-8")
    if low.endswith(".csv"):
        return list(csv.DictReader(io.StringIO(text)))
    if low.endswith(".json"):
        data = json.loads(text)
        if not isinstance(data, list):
            raise SourceError("source.path: a .json manifest must be a list of rows")
        return data
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise SourceError(f"source.path: line {n} is not valid JSON ({e})") from None
    return rows


def manifest_rows(src: ManifestSource, storage_options: dict | None = None) -> SourceRows:
    base = posixpath.dirname(src.path) if "://" in src.path else str(PurePosixPath(src.path).parent)
    dataset = _dataset_name(src.dataset, src.path)
    rows, seen = [], set()
    for n, rec in enumerate(_read_manifest(src.path, storage_options)):
        if not isinstance(rec, dict) or not rec.get("image"):
            rows.append({"image_id": f"{dataset}/#row{n}", "dataset": dataset, "error": "source: row has no `image`"})
            continue
        image = str(rec["image"])
        iid = str(rec.get("image_id") or f"{dataset}/{image}")
        row = {"image_id": iid, "dataset": dataset, "uri": _join(base, image)}
        if iid in seen:
            row["image_id"] = f"{iid}#dup{n}"
            row["error"] = f"source: image_id {iid!r} appears more than once"
        seen.add(row["image_id"])
        meta = {}
        for k, v in rec.items():
            if k in ("image", "image_id", "annotations") or v is None or v == "":
                continue
            if isinstance(v, str) and k in ("K", "g_cam"):
                try:
                    v = json.loads(v)
                except json.JSONDecodeError as e:
                    row["error"] = row.get("error") or f"source: column `{k}` is not valid JSON ({e}): {v[:80]!r}"
                    continue
            meta[k] = _join(base, v) if k in FILE_COLUMNS and isinstance(v, str) else v
        anns, problem = _manifest_annotations(rec.get("annotations"))
        row["annotations"] = anns
        if problem:
            row["error"] = row.get("error") or f"source: column `annotations` {problem}"
        row["meta"] = json.dumps(meta)
        rows.append(row)
    categories: list[dict] = []
    if src.categories:
        try:
            with fsspec.open(src.categories, "rb", **(storage_options or {})) as f:
                data = json.load(f)
        except (FileNotFoundError, json.JSONDecodeError) as e:
            raise SourceError(f"source.categories: cannot read {src.categories!r} ({e})") from None
        items = data.get("categories", []) if isinstance(data, dict) else data
        categories = check_categories(items, f"source.categories ({src.categories})")
    return SourceRows(_table(rows), categories)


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
    return (value if isinstance(value, str) else json.dumps(parsed)), ""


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
    for n, c in enumerate(items):
        if not isinstance(c, dict) or "id" not in c:
            continue
        if not _is_int_id(c["id"]):
            raise SourceError(
                f"{where}: categories[{n}] {json.dumps(c, default=str)[:200]} has id {c['id']!r}; "
                "category ids must be integers"
            )
        categories.append(c)
    return categories


def load_source(src, storage_options: dict | None = None) -> SourceRows:
    """Rows for any configured source."""
    if isinstance(src, FolderSource):
        return folder_rows(src, storage_options)
    if isinstance(src, CocoSource):
        return coco_rows(src, storage_options)
    if isinstance(src, ManifestSource):
        return manifest_rows(src, storage_options)
    if isinstance(src, IndexSource):
        from pipeline.coco_index import index_rows

        return index_rows(src.path, storage_options)
    raise SourceError(f"unsupported source type {type(src).__name__}")


def fetch_batch(batch: dict, storage_options: dict | None = None) -> dict:
    """Read each row's image (and files named in its meta) into `*_bytes` columns.

    A missing or unreadable file becomes the row's error; the batch goes on.
    """
    import numpy as np

    n = len(batch["image_id"])
    errors = np.array([e or "" for e in batch["error"]], dtype=object)
    image_bytes = np.empty(n, dtype=object)
    extra = {c: np.empty(n, dtype=object) for c in FILE_COLUMNS}
    for i in range(n):
        image_bytes[i] = b""
        for c in FILE_COLUMNS:
            extra[c][i] = b""
        if errors[i]:
            continue
        meta = json.loads(batch["meta"][i]) if batch["meta"][i] else {}
        try:
            image_bytes[i] = _read(str(batch["uri"][i]), storage_options)
            for c in FILE_COLUMNS:
                if isinstance(meta.get(c), str):
                    extra[c][i] = _read(meta[c], storage_options)
        except FileNotFoundError as e:
            errors[i] = f"fetch: missing file {e.filename or e}"
        except (PermissionError, IsADirectoryError) as e:
            errors[i] = f"fetch: unreadable file {getattr(e, 'filename', '') or e} ({type(e).__name__})"
        except OSError as e:
            errors[i] = f"fetch: cannot read file ({type(e).__name__}: {e})"
    batch["error"] = errors
    batch["image_bytes"] = image_bytes
    for c, v in extra.items():
        batch[f"{c}_bytes"] = v
    return batch


def _read(uri: str, storage_options: dict | None) -> bytes:
    with fsspec.open(uri, "rb", **(storage_options or {})) as f:
        return f.read()
