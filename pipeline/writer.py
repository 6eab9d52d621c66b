"""Write lifted scenes, index parts and run.json under an output root (local or object store).

Layout (see DESIGN.md, "Output layout"); every path is a deterministic function of the image id
or the batch key, so a rerun overwrites and never duplicates::

    run.json                          resolved config + config hash + versions, created once
    scenes/<xx>/<safe>-<hash20>/      Pointcept DefaultDataset assets:
        coord.npy   (N,3) float32, metres, world frame (z up)
        color.npy   (N,3) uint8, 0-255
        normal.npy  (N,3) float32, unit, world frame
        segment.npy (N,)  int32, -1 = none
        instance.npy(N,)  int32, -1 = none
        depth.png   (H,W) uint16, millimetres, 0 = invalid (the pseudo-RGBD half)
        camera.json K, R, t, scale, method, provenance, ... plus "image_id"
        objects.json per-instance records
    index/part-<key>~<tag>.parquet    one summary row per scene of a write task (tag: the run's)
    index/compacted-<hash>.parquet    committed parts folded into one (compact_index)
    categories.json                   the run's category table: segment k = categories[k]

A scene's files are each written atomically, but a scene is only *done* once a commit marker
(:mod:`pipeline.commits`) lists its id; the marker is written after everything here.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import uuid
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.commits import CommitLog, check_key
from pipeline.depth_png import encode_depth_png
from pipeline.storage import Root

__all__ = [
    "SCENES_DIR",
    "INDEX_DIR",
    "RUN_JSON",
    "POINT_FILES",
    "scene_dir",
    "encode_scene",
    "write_scene",
    "load_scene",
    "index_part_path",
    "writer_tag",
    "write_index_part",
    "read_index",
    "read_index_and_unindexed",
    "compact_index",
    "write_run_json",
    "read_run_json",
    "category_table",
    "write_categories",
    "read_categories",
]

SCENES_DIR = "scenes"
INDEX_DIR = "index"
RUN_JSON = "run.json"
CATEGORIES_FILE = "categories.json"

# Per-point arrays: name -> (dtype, trailing shape). Pointcept's DefaultDataset reads these names.
POINT_FILES: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "coord": (np.dtype(np.float32), (3,)),
    "color": (np.dtype(np.uint8), (3,)),
    "normal": (np.dtype(np.float32), (3,)),
    "segment": (np.dtype(np.int32), ()),
    "instance": (np.dtype(np.int32), ()),
}
DEPTH_FILE = "depth.png"
CAMERA_FILE = "camera.json"
OBJECTS_FILE = "objects.json"

# Columns every index row has; a scene's own summary may not reuse these names.
_ROW_KEYS = ("image_id", "scene_dir", "n_points", "n_objects", "bytes_written")

_SAFE_MAX = 96  # keeps a scene folder name (safe part + '-' + 20 hex) far below the 255-byte limit
_HASH_HEX = 20
# Scenes written before were named with 10 hex (40 bits): ids that sanitise alike (a long common prefix,
# names of the same length in another script) shared a folder after ~10⁶ of them, one scene overwriting
# the other while both counted as done (QA). load_scene still finds a scene by that name.
_OLD_HASH_HEX = 10
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


# ----------------------------------------------------------------------------- paths
def _id_digest(image_id: str) -> str:
    if not isinstance(image_id, str):
        raise ValueError(f"image_id must be str, got {type(image_id).__name__}")
    if image_id == "":
        raise ValueError("image_id is empty")
    # surrogatepass: ids decoded from odd file names may hold lone surrogates; still hash them.
    return hashlib.sha1(image_id.encode("utf-8", "surrogatepass")).hexdigest()


def id_hash64(image_id: str) -> int:
    """The first 8 bytes of sha1(image_id), little-endian: a per-image number that is the same on every
    machine and Python (export's subsample seed, the splits' side of an image)."""
    return int.from_bytes(hashlib.sha1(image_id.encode("utf-8", "surrogatepass")).digest()[:8], "little")


def scene_dir(image_id: str) -> str:
    """Root-relative folder of a scene: ``scenes/<xx>/<safe>-<hash20>``.

    ``<xx>`` is the first 2 hex chars of sha1(image_id) (256 fan-out folders, so none holds
    millions of entries); ``<safe>`` is the id with every character outside ``[A-Za-z0-9._-]``
    replaced by ``_``, leading dots removed, a leading ``-`` made ``_`` and cut to 96 characters, so
    the name can never be ``..``, hidden, absolute, nested or read as a shell command's option. The
    20-hex (80-bit) sha1 suffix keeps ids that sanitise alike (``a/b``, ``a_b``, ``a?b``, ids that
    differ only after their 96th character) apart: 10⁹ such ids share a folder with a chance of about
    4e-7. ``image_id`` is untrusted text; it is stored verbatim in camera.json, which
    :func:`load_scene` checks.
    """
    return _scene_dir(image_id, _HASH_HEX)


def _scene_dir(image_id: str, hash_hex: int) -> str:
    """The folder of scene_dir's rule with hash_hex hex digits; the 10-hex names of older roots also kept
    a leading "-", which a shell reads as an option (`rm *`, `tar cf x *` in an export, QA)."""
    digest = _id_digest(image_id)
    safe = _UNSAFE.sub("_", image_id).lstrip(".")[:_SAFE_MAX] or "_"
    if hash_hex != _OLD_HASH_HEX and safe.startswith("-"):
        safe = "_" + safe[1:]
    return f"{SCENES_DIR}/{digest[:2]}/{safe}-{digest[:hash_hex]}"


# ----------------------------------------------------------------------------- encoding
class NpyBlob:
    """One .npy file as its header plus the array's own buffer, so a local write streams the
    array without serialising a copy of it first (a 16 MP scene's arrays are ~560 MiB).

    The bytes are those of ``np.save`` (format 1.0, or 2.0 when the header needs it). Storage
    writes ``chunks()`` to local files and ``bytes(blob)`` (one copy) to object stores.
    """

    def __init__(self, arr: np.ndarray):
        self.array = np.ascontiguousarray(arr)
        head = io.BytesIO()
        header = np.lib.format.header_data_from_array_1_0(self.array)
        try:
            np.lib.format.write_array_header_1_0(head, header)
        except ValueError:  # a header longer than 65535 bytes (absurd shapes): format 2.0, as np.save
            head = io.BytesIO()
            np.lib.format.write_array_header_2_0(head, header)
        self.header = head.getvalue()

    def __len__(self) -> int:
        return len(self.header) + self.array.nbytes

    def chunks(self):
        """The file's bytes as two buffers: the header and the array's memory."""
        yield self.header
        yield memoryview(self.array).cast("B") if self.array.size else b""

    def __bytes__(self) -> bytes:
        return self.header + self.array.tobytes()


def _json_default(obj: Any) -> Any:
    # The lifting operator may hand over numpy values; JSON gets their plain Python form.
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _json_bytes(obj: Any, what: str) -> bytes:
    try:
        # allow_nan=False: NaN/Infinity are not JSON and most readers outside Python reject them.
        text = json.dumps(obj, default=_json_default, allow_nan=False, ensure_ascii=False, indent=1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not strict JSON: {exc}") from exc
    return text.encode("utf-8")


def _point_array(scene: Mapping[str, Any], name: str) -> np.ndarray:
    dtype, tail = POINT_FILES[name]
    if name not in scene:
        raise ValueError(f"scene is missing {name!r}")
    arr = np.asarray(scene[name])
    if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail:
        want = "(N," + ",".join(map(str, tail)) + ")" if tail else "(N,)"
        raise ValueError(f"scene[{name!r}] has shape {arr.shape}, expected {want}")
    if arr.dtype != dtype:
        if not np.can_cast(arr.dtype, dtype, "safe"):
            raise ValueError(f"scene[{name!r}] has dtype {arr.dtype}, expected {dtype} (no lossy casts)")
        arr = arr.astype(dtype)
    if dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"scene[{name!r}] has non-finite values")
    return arr


def _summary_value(key: str, value: Any) -> Any:
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, str | int | float | bool):
        return value
    raise ValueError(f"scene['summary'][{key!r}] must be a flat scalar, got {type(value).__name__}")


def encode_scene(scene: Mapping[str, Any]) -> tuple[str, dict[str, bytes], dict[str, Any]]:
    """Validate a lifted scene and encode its files.

    Returns ``(scene_dir, {relpath: bytes or NpyBlob}, summary_row_without_bytes)``. Raises ``ValueError``
    naming the offending field for a scene that breaks the contract (module doc), so a writer
    stage can record it as the image's failure reason.
    """
    image_id = scene.get("image_id")
    folder = scene_dir(image_id)  # validates image_id
    arrays = {name: _point_array(scene, name) for name in POINT_FILES}
    n = arrays["coord"].shape[0]
    for name, arr in arrays.items():
        if arr.shape[0] != n:
            raise ValueError(f"scene[{name!r}] has {arr.shape[0]} points, coord has {n}")

    if "depth_mm" not in scene:
        raise ValueError("scene is missing 'depth_mm'")
    depth = np.asarray(scene["depth_mm"])
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(f"scene['depth_mm'] must be a non-empty (H,W) array, got shape {depth.shape}")
    if depth.dtype != np.uint16:
        raise ValueError(f"scene['depth_mm'] has dtype {depth.dtype}, expected uint16 millimetres")
    png = encode_depth_png(depth)  # the sub filter, deflate level 1 (pipeline/depth_png.py)

    camera = scene.get("camera")
    if not isinstance(camera, Mapping):
        raise ValueError(f"scene['camera'] must be a dict, got {type(camera).__name__}")
    if "image_id" in camera and camera["image_id"] != image_id:
        raise ValueError("scene['camera']['image_id'] differs from scene['image_id']")
    objects = scene.get("objects")
    if not isinstance(objects, Sequence) or isinstance(objects, str | bytes):
        raise ValueError(f"scene['objects'] must be a list, got {type(objects).__name__}")
    summary = scene.get("summary") or {}
    if not isinstance(summary, Mapping):
        raise ValueError(f"scene['summary'] must be a dict, got {type(summary).__name__}")
    clash = sorted(set(summary) & set(_ROW_KEYS))
    if clash:
        raise ValueError(f"scene['summary'] may not use the reserved index columns {clash}")

    files: dict[str, Any] = {f"{folder}/{name}.npy": NpyBlob(arr) for name, arr in arrays.items()}
    files[f"{folder}/{DEPTH_FILE}"] = png
    # The id goes into camera.json so a scene folder says which image it came from.
    files[f"{folder}/{CAMERA_FILE}"] = _json_bytes({"image_id": image_id, **camera}, "scene['camera']")
    files[f"{folder}/{OBJECTS_FILE}"] = _json_bytes(list(objects), "scene['objects']")

    row: dict[str, Any] = {
        "image_id": image_id,
        "scene_dir": folder,
        "n_points": int(n),
        "n_objects": len(objects),
    }
    row.update({str(k): _summary_value(str(k), v) for k, v in summary.items()})
    return folder, files, row


# ----------------------------------------------------------------------------- scenes
def write_scene(root: Root, scene: Mapping[str, Any]) -> dict[str, Any]:
    """Write one lifted scene's files, each atomically, and return its index row.

    The row holds ``image_id, scene_dir, n_points, n_objects, bytes_written`` and then the
    scene's ``summary`` scalars. Raises ``ValueError`` for a scene that breaks the contract
    (nothing is written then) and ``OSError`` for storage failures.
    """
    folder, files, row = encode_scene(scene)
    # A run killed mid-write may have left temp files here (this image is not committed); another run
    # on the root may be writing the same scene now: only dead writers' temps go (remove_stale_temps).
    root.remove_stale_temps(folder)
    total = root.write_many_atomic(files)
    row["bytes_written"] = total
    # Keep the fixed columns first, in a stable order, for readable index tables.
    ordered = {k: row[k] for k in _ROW_KEYS}
    ordered.update({k: v for k, v in row.items() if k not in ordered})
    return ordered


def load_scene(root: Root, image_id: str, folder: str | None = None) -> dict[str, Any]:
    """Read a scene back: the contract's arrays, ``depth_mm``, ``camera`` and ``objects``.

    ``camera`` comes back without the ``image_id`` the writer added. Raises
    ``FileNotFoundError`` when the scene is not there and ``ValueError`` when the folder holds
    another image's scene. folder: where the scene is (the index's scene_dir); by default its name,
    or the 10-hex name of a scene written before 20-hex names.
    """
    if folder is None:
        folder = scene_dir(image_id)
        if not root.exists(f"{folder}/{CAMERA_FILE}") and root.exists(
            f"{_scene_dir(image_id, _OLD_HASH_HEX)}/{CAMERA_FILE}"
        ):
            folder = _scene_dir(image_id, _OLD_HASH_HEX)
    names = [f"{folder}/{name}.npy" for name in POINT_FILES]
    names += [f"{folder}/{DEPTH_FILE}", f"{folder}/{CAMERA_FILE}", f"{folder}/{OBJECTS_FILE}"]
    blobs = root.read_many(names)
    camera = _json_file(blobs, f"{folder}/{CAMERA_FILE}")
    stored_id = camera.pop("image_id", None) if isinstance(camera, dict) else None
    if stored_id != image_id:
        raise ValueError(f"{folder} holds the scene of image {stored_id!r}, not {image_id!r}")
    out: dict[str, Any] = {"image_id": image_id}
    for name in POINT_FILES:
        try:
            out[name] = np.load(io.BytesIO(blobs[f"{folder}/{name}.npy"]), allow_pickle=False)
        except (ValueError, EOFError) as e:
            # numpy reads a file without the .npy header as a pickle and advises loading it with
            # allow_pickle (export printed that advice for a truncated or overwritten scene file, QA)
            what = "no .npy header" if "pickled" in str(e) else " ".join(str(e).split())[:200]
            raise ValueError(f"{folder}/{name}.npy is not a readable .npy array ({what})") from None
    from operators.stages.png import decode_png  # here: numba loads only where scenes are read

    data = blobs[f"{folder}/{DEPTH_FILE}"]
    depth = decode_png(data)  # ISA-L and a compiled unfilter; None: a file it leaves to OpenCV
    if depth is None:
        depth = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise ValueError(f"{folder}/{DEPTH_FILE} is not a readable PNG")
    out["depth_mm"] = depth
    out["camera"] = camera
    out["objects"] = _json_file(blobs, f"{folder}/{OBJECTS_FILE}")
    return out


def _json_file(blobs: Mapping[str, bytes], name: str) -> Any:
    """A scene's JSON file, or ValueError naming it (a bare JSONDecodeError named no file, QA)."""
    try:
        return json.loads(blobs[name])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{name} is not readable JSON ({' '.join(str(e).split())[:200]})") from None


# ----------------------------------------------------------------------------- index
def writer_tag(run_id: str) -> str:
    """The tag a run's index parts carry (8 hex digits of its id; "" for none)."""
    return hashlib.sha1(run_id.encode("utf-8")).hexdigest()[:8] if run_id else ""


def index_part_path(key: str, tag: str = "") -> str:
    """Root-relative path of the index part of write task ``key`` written by the run of ``tag``
    (writer_tag): ``index/part-<key>~<tag>.parquet`` (``~`` is in no key), or ``part-<key>.parquet``."""
    return f"{INDEX_DIR}/part-{check_key(key)}{'~' + tag if tag else ''}.parquet"


def write_index_part(root: Root, rows: Sequence[Mapping[str, Any]], key: str, tag: str = "") -> str | None:
    """Write ``index/part-<key>[~<tag>].parquet`` (one row per scene) atomically; return its path.

    ``key`` is the write task's batch key (:func:`pipeline.commits.batch_key`), so a retried task
    overwrites its own part; ``tag`` names the run (writer_tag), so that two runs lifting the same
    batch at once never overwrite each other's part (the one that lost the commit wrote last, and
    the winner's rows were gone: committed scenes without an index row). Columns are the union of
    the rows' keys (missing values are null). With no rows (every image of the batch failed) nothing
    is written and None is returned.
    """
    relpath = index_part_path(key, tag)
    if not rows:
        return None
    names: dict[str, None] = {}
    for row in rows:
        names.update(dict.fromkeys(row))
    columns = {}
    for name in names:
        values = [row.get(name) for row in rows]
        try:
            columns[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
            raise ValueError(f"index column {name!r} mixes types: {exc}") from exc
    buf = io.BytesIO()
    pq.write_table(pa.table(columns), buf, compression="zstd")
    root.write_bytes_atomic(relpath, buf.getvalue())
    return relpath


_PART_HEAD, _PART_TAIL = f"{INDEX_DIR}/part-", ".parquet"
_COMPACTED_HEAD = f"{INDEX_DIR}/compacted-"


def _part_key(path: str) -> str:
    """The write task key of an index part's path (index_part_path undone, its writer tag dropped)."""
    return path[len(_PART_HEAD) : -len(_PART_TAIL)].split("~", 1)[0]


def _index_files(root: Root, committed_only: bool) -> tuple[list[str], list[str], pa.Array | None]:
    """(compacted files, part files, ids lifted ok) under index/; with committed_only, parts only of
    committed tasks, and the ids the markers list as lifted (None without it)."""
    names = root.list(INDEX_DIR)
    compacted = [p for p in names if p.startswith(_COMPACTED_HEAD) and p.endswith(_PART_TAIL)]
    parts = [p for p in names if p.startswith(_PART_HEAD) and p.endswith(_PART_TAIL)]
    done = None
    if committed_only:
        committed, done = CommitLog(root).keys_and_done()
        parts = [p for p in parts if _part_key(p) in committed]
    return compacted, parts, done


def _committed_rows(table: pa.Table, done: pa.Array | None) -> pa.Table:
    """The rows of images the markers list as lifted. A batch two runs lifted at once has a part of
    each; the losing run's may list an image the winning marker failed (or a part a killed task left
    under a key later committed may list one): such rows name no committed scene."""
    if done is None or not table.num_rows:
        return table
    keep = pc.is_in(table["image_id"], value_set=done)
    return table if pc.all(keep).as_py() else table.filter(keep)


def _read_index_files(root: Root, paths: Sequence[str]) -> pa.Table:
    """The files' rows as one table, one row per image_id (the last file's, in `paths` order)."""
    if not paths:
        return pa.table({name: pa.array([], pa.null()) for name in _ROW_KEYS})
    blobs = root.read_many(paths)
    tables = []
    for p in paths:
        try:
            tables.append(pq.read_table(pa.BufferReader(blobs[p])))
        except (pa.ArrowInvalid, OSError) as exc:  # damaged on disk or in the store: written atomically
            raise ValueError(
                f"{root.path(p)} is unreadable ({exc}). Restore it from a backup; or move it out of index/: its "
                "scenes stay lifted (their commit markers), but export, report and splits then leave them out"
            ) from exc
    table = pa.concat_tables(tables, promote_options="permissive")
    ids = table["image_id"]
    if pc.count_distinct(ids).as_py() == len(ids):
        return table
    # A compaction killed before it removed its inputs leaves their rows twice (the same rows).
    last = {iid: n for n, iid in enumerate(ids.to_pylist())}
    return table.take(pa.array(sorted(last.values())))


def read_index(root: Root, committed_only: bool = True) -> pa.Table:
    """All index parts as one table, one row per scene.

    With ``committed_only`` (the default) only parts whose write task has a commit marker are
    read: a task killed between writing its part and its marker is redone later under another
    key, and its orphan part must not count twice; and only rows of images a marker lists as
    lifted are kept (two runs lifting one batch at once each leave a part). Compacted files
    (:func:`compact_index`) hold committed rows only and are always read. Parts with different
    summary columns are unified (missing columns become null).
    """
    return _read_committed(root, committed_only)[0]


def _read_committed(root: Root, committed_only: bool) -> tuple[pa.Table, pa.Array | None]:
    """(read_index's table, the ids the markers list as lifted; None without committed_only)."""
    compacted, parts, done = _index_files(root, committed_only)
    return _committed_rows(_read_index_files(root, sorted(compacted) + sorted(parts)), done), done


def read_index_and_unindexed(root: Root) -> tuple[pa.Table, int]:
    """(read_index(root), how many lifted images the commit markers name that have no row in it), from
    one read of the markers: their index part is gone, as in a partly copied or synced root. `lift3d
    status` and a resumed run count them as done, but export, report and splits read the index and
    would leave them out."""
    index, done = _read_committed(root, committed_only=True)
    if not len(done):
        return index, 0
    have = index["image_id"] if index.num_rows else pa.array([], pa.string())
    return index, len(done) - pc.sum(pc.is_in(done, value_set=have)).as_py()


UNINDEXED_NOTE = (
    "{n} lifted scene(s) have a commit marker but no index row (their index/ part is missing: a partly "
    "copied or synced root?) and are left out; copy the root's index/ folder again"
)


def compact_index(root: Root, min_files: int = 2) -> dict[str, Any]:
    """Fold the committed index parts, and earlier compacted files, into one
    ``index/compacted-<hash>.parquet``; return counts. A million-image root has ~10⁵ parts, one per
    write task, which every read of the index (report, export, eval) would fetch one by one.

    Safe at any kill point: the new file is written atomically before any input is removed, and
    read_index keeps one row per image should both be there. Parts of uncommitted tasks are left.
    Does nothing with fewer than ``min_files`` inputs. One process at a time.
    """
    compacted, parts, done = _index_files(root, committed_only=True)
    inputs = sorted(compacted) + sorted(parts)
    if len(inputs) < max(2, min_files):
        return {"files_in": len(inputs), "rows": None, "compacted": None}
    table = _committed_rows(_read_index_files(root, inputs), done)
    digest = hashlib.sha1("\n".join(inputs).encode("utf-8")).hexdigest()
    out = f"{_COMPACTED_HEAD}{digest}{_PART_TAIL}"
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", row_group_size=262_144)
    root.write_bytes_atomic(out, buf.getvalue())
    root.remove_many([p for p in inputs if p != out])
    return {"files_in": len(inputs), "rows": table.num_rows, "compacted": out}


# ----------------------------------------------------------------------------- run.json
OUTPUTS_REV = 4
"""Revision of the rules that make a scene from the same inputs and config: scenes of one config
hash but of different revisions may differ. Every scene's camera.json and every run's journal
record name it; a run continuing a root written at another revision says so, and `lift3d status`
lists the revisions a root holds.

1: lift3d up to commit a8420a9 (its journals lack the field; roots older than the journal show
   no revision at all).
2: 3D boxes keep gaps up to 4 pixel footprints (small objects no longer collapse); numeric text in
   boxes and polygons is refused; COCO `images` sizes are checked (EXIF quarter turns, resized
   copies); 16-bit and float grey images decode to their picture.
3: a yaw box whose points outline a right triangle (two faces of a box, its top hidden) takes the
   rectangle along the legs, not the tied one along the hypotenuse (13-27° of yaw); depth inputs of
   images downscaled at decode are sampled at the new pixels' centres (interpolated on smooth
   surfaces), not half a source pixel off.
4: a box_masks mask is clipped to its prompt box grown by 2 px + 5 % of its side; COCO annotations
   find their image by the id's text (7 and "7" one id, 7.0 another: only JSONs whose ids mix types
   change); the flying-pixel filter does not judge pixels whose 5×5 window holds fewer than 7 valid
   depths (sparse depth keeps more points).
"""


def write_run_json(
    root: Root, resolved_config: Mapping[str, Any], config_hash: str, versions: Mapping[str, Any]
) -> dict[str, Any]:
    """Create ``run.json`` if the root has none, and return the run.json that is there.

    The caller compares ``result["config_hash"]`` with its own to refuse continuing a root made
    with another config; when this call created the file the two are equal by construction.
    """
    if not isinstance(config_hash, str) or not config_hash:
        raise ValueError("config_hash must be a non-empty str")
    doc = {
        "config_hash": config_hash,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        # Names this root among others of one config made in the same second (an export's source).
        "root_id": uuid.uuid4().hex,
        "versions": dict(versions),
        "config": dict(resolved_config),
    }
    root.write_if_absent(RUN_JSON, _json_bytes(doc, "run.json"))
    existing = read_run_json(root)
    if existing is None:  # pragma: no cover - only if someone deletes it between the two calls
        raise FileNotFoundError(f"{root.path(RUN_JSON)} vanished right after it was created")
    return existing


def scrub_run_json(root: Root, existing: Mapping[str, Any], scrub) -> bool:
    """Rewrite run.json with its config's storage_options passed through `scrub` (the credentials
    left out), when that changes them: roots started before credentials were kept out of run.json.
    The rest is kept byte for byte in meaning; True if it was rewritten."""
    conf = existing.get("config")
    if not isinstance(conf, Mapping) or not isinstance(conf.get("storage_options"), Mapping):
        return False
    clean = scrub(conf["storage_options"])
    if clean == conf["storage_options"]:
        return False
    doc = {**existing, "config": {**conf, "storage_options": clean}}
    root.write_bytes_atomic(RUN_JSON, _json_bytes(doc, "run.json"))
    return True


def read_run_json(root: Root) -> dict[str, Any] | None:
    """The root's run.json, or None when the root has none yet."""
    try:
        data = root.read_bytes(RUN_JSON)
    except FileNotFoundError:
        return None
    try:
        doc = json.loads(data)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{root.path(RUN_JSON)} is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict) or "config_hash" not in doc:
        raise ValueError(f"{root.path(RUN_JSON)} is not a lift3d run.json (no config_hash)")
    return doc


def no_run_json(root: Root, shown: object = None) -> str:
    """Why a root has no run.json, in words: a local folder that is not there (or is a file) says so
    (QA: `lift3d status /nonexist` said it "holds no lift3d run"). shown: how to name the root."""
    name = root if shown is None else shown
    if root.is_local and not os.path.isdir(root.path()):
        return f"{name}: no such folder" if not os.path.exists(root.path()) else f"{name} is a file, not an output root"
    if root.is_s3:  # a bucket that is not there says so
        bucket = root.fs_root.strip("/").partition("/")[0]
        try:
            there = root.fs.exists(bucket)
        except Exception:  # noqa: BLE001 — a store that will not say: the plain words
            there = True
        if bucket and not there:
            return f"{name}: no such bucket {bucket!r} (or these credentials may not see it)"
    return f"{name} holds no lift3d run (no run.json)"


# ----------------------------------------------------------------------------- categories.json
def category_table(categories: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows of categories.json: ``{segment, id, name}`` per category, in the run's order (a
    point's ``segment`` is its category's place in that order), plus any other fields it had."""
    rows = []
    for k, c in enumerate(categories):
        extra = {f: v for f, v in c.items() if f not in ("segment", "id", "name")}
        rows.append({"segment": k, "id": int(c["id"]), "name": str(c.get("name", c["id"])), **extra})
    return rows


def write_categories(root: Root, categories: Sequence[Mapping[str, Any]], replace: bool = False) -> list[dict]:
    """Create ``categories.json`` (see :func:`category_table`) if the root has none, or always with
    ``replace``; return the table that is there."""
    table = category_table(categories)
    doc = _json_bytes({"categories": table}, "categories.json")
    if replace:
        root.write_bytes_atomic(CATEGORIES_FILE, doc)
    elif not root.write_if_absent(CATEGORIES_FILE, doc):
        return read_categories(root) or []  # an earlier start's table
    return json.loads(doc)["categories"]  # as a reader of the file gets it


def read_categories(root: Root) -> list[dict] | None:
    """The root's category table (rows of :func:`category_table`), or None when it has none
    (roots written before lift3d stored it)."""
    try:
        doc = json.loads(root.read_bytes(CATEGORIES_FILE))
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{root.path(CATEGORIES_FILE)} is not valid JSON: {exc}") from exc
    rows = doc.get("categories") if isinstance(doc, dict) else None
    if not isinstance(rows, list):
        raise ValueError(f"{root.path(CATEGORIES_FILE)} holds no `categories` list")
    return rows
