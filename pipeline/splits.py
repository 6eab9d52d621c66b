"""`lift3d splits`: split files of a root's committed scenes, as Pointcept's `DefaultDataset` reads them.

Pointcept lists a split either by globbing ``data_root/<split>/*`` or, when ``data_root/<split>``
is a file, from the JSON list of scene folders in it, each relative to ``data_root``
(Pointcept/Pointcept pointcept/datasets/defaults.py, ``get_data_list``). The glob does not fit a
root: ``scenes/`` holds the 256 hash-prefix folders, not scenes, and ``scenes/*`` also picks up
the folder of any image whose write was killed before its commit and never lifted since. The
split files list the committed scenes only (the index), so ``data_root=ROOT,
split="splits/train.json"`` reads exactly those.

Files, in ROOT (local or object store), each a JSON list of ``scenes/<xx>/<name>`` sorted::

    splits/all.json     every committed scene
    splits/train.json   the scenes not held out (with --val)
    splits/val.json     a fixed share of them, held out (with --val)
    splits/share.json   {"val": that share}, which a rerun without --val keeps (not a list: no split)

An image's side is a function of its id alone (writer.id_hash64, as a number in [0, 1), below
`val` → val), so as a root grows, rewriting the files only adds scenes: none moves between train
and val, and two roots of the same images split them alike.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

from pipeline.sources import some_names
from pipeline.storage import Root, open_root
from pipeline.writer import (
    POINT_FILES,
    UNINDEXED_NOTE,
    id_hash64,
    no_run_json,
    read_index_and_unindexed,
    read_run_json,
)

SPLITS_DIR = "splits"


def held_out(image_id: str, val: float) -> bool:
    """Whether an image goes to val: its id_hash64, as a fraction of 2⁶⁴, below val."""
    return id_hash64(image_id) / 2.0**64 < val


SHARE_FILE = f"{SPLITS_DIR}/share.json"
"""The --val of the root's last split ({"val": 0.05}): a rerun without --val keeps it (it removed train.json
and val.json, QA)."""


def write_splits(
    output: str | Root,
    storage_options: Mapping[str, Any] | None = None,
    val: float | None = None,
    notes: list[str] | None = None,
) -> dict:
    """Write the split files of a root's committed scenes (module doc); returns {file: scenes}.
    val: the share held out as val.json; None, the root's last split's (SHARE_FILE), else 0 (all.json only).

    On a local root, a committed scene whose folder (or one of its point files) is gone is left out, and a line
    saying so is appended to `notes`: Pointcept's loader would fail on it far into a training job's start
    (on an object store each scene would cost a request; they are listed as committed).
    Raises FileNotFoundError for a root without run.json, ValueError for val outside [0, 1), for a root
    with no committed scene, and for a --val that leaves train or val empty (nothing is written)."""
    if val is not None and not 0.0 <= val < 1.0:
        raise ValueError(f"--val must be in [0, 1), got {val}")
    root = open_root(output, dict(storage_options or {}))
    if read_run_json(root) is None:
        raise FileNotFoundError(no_run_json(root))
    if val is None:
        val = last_share(root)
        if val and notes is not None:
            notes.append(
                f"note: --val {val:g}, the share of this root's last split ({SHARE_FILE}); --val 0 for all.json only"
            )
    index, unindexed = read_index_and_unindexed(root)
    scenes: dict[str, str] = {}
    if index.num_rows:
        for iid, folder in zip(index["image_id"].to_pylist(), index["scene_dir"].to_pylist(), strict=True):
            scenes[str(iid)] = str(folder)
    if unindexed:  # a split without them would train on a subset no one chose
        raise ValueError(f"{root}: {UNINDEXED_NOTE.format(n=unindexed)}; no split written")
    gone: list[str] = []
    if root.is_local:
        # Every point file: Pointcept's loader fills a missing instance/segment with −1 without a word (QA)
        missing = {i: m for i, folder in scenes.items() if (m := _missing_point_files(root.path(folder)))}
        gone = sorted(missing)
        if gone and notes is not None:
            files = sorted({f for m in missing.values() for f in m})
            notes.append(
                f"note: {len(gone)} committed scene(s) miss their folder or point files ({', '.join(files)}: "
                f"deleted or moved?) and are left out: {some_names(gone)}; `lift3d status` still counts them as done"
            )
        for i in gone:
            del scenes[i]
    shared = len(scenes) - len(set(scenes.values()))
    if shared:  # two ids in one folder (10-hex names, before writer._HASH_HEX): one scene overwrote the other
        seen: set[str] = set()
        for i, folder in sorted(scenes.items()):
            if folder in seen:
                del scenes[i]
            seen.add(folder)
        if notes is not None:
            notes.append(
                f"note: {shared} committed scene folder(s) are named for more than one image id (an older lift3d's "
                "10-hex names): each holds the last image written there and is listed once"
            )
    if not scenes:
        if gone:
            raise ValueError(
                f"{root}: all {len(gone)} committed scenes miss their folder or point files: no split to write"
            )
        raise ValueError(f"{root} has no committed scenes yet: no split to write")
    lists = {"all": sorted(scenes.values())}
    if val > 0:
        lists["train"] = sorted(d for i, d in scenes.items() if not held_out(i, val))
        lists["val"] = sorted(d for i, d in scenes.items() if held_out(i, val))
        empty = [name for name in ("train", "val") if not lists[name]]
        if empty:  # Pointcept's loader fails on an empty split, far into a training job's start
            raise ValueError(
                f"splits/{empty[0]}.json would list no scene ({len(scenes)} committed, --val {val:g}): "
                "choose another --val, or lift more images first"
            )
    files = {f"{SPLITS_DIR}/{name}.json": json.dumps(v, indent=0).encode() for name, v in lists.items()}
    root.write_many_atomic({**files, SHARE_FILE: json.dumps({"val": val}).encode()})
    if val == 0:  # files of an earlier split with --val would not match all.json any more
        old = [f for f in (f"{SPLITS_DIR}/train.json", f"{SPLITS_DIR}/val.json") if root.exists(f)]
        root.remove_many(old)
        if old and notes is not None:
            notes.append(f"note: removed {' and '.join(old)} of an earlier --val split: they would not match all.json")
    return {f"{SPLITS_DIR}/{name}.json": len(v) for name, v in lists.items()}


def _missing_point_files(folder: str) -> list[str]:
    """The point files (POINT_FILES' .npy) a local scene folder lacks, all of them when it is gone: one
    listing of the folder, not a stat a file (a root holds millions of scenes)."""
    want = [f"{name}.npy" for name in POINT_FILES]
    try:
        with os.scandir(folder) as it:
            have = {e.name for e in it if e.is_file()}
    except OSError:  # gone, or unreadable (permissions, a stale NFS handle): left out with the note, as before
        return want
    return [f for f in want if f not in have]


def last_share(root: Root) -> float:
    """The --val the root's last split used (SHARE_FILE), 0 without one (or one that is not ours)."""
    try:
        val = json.loads(root.read_bytes(SHARE_FILE)).get("val")
    except (FileNotFoundError, ValueError, AttributeError):
        return 0.0
    return float(val) if isinstance(val, int | float) and not isinstance(val, bool) and 0 <= val < 1 else 0.0


__all__ = ["SHARE_FILE", "SPLITS_DIR", "held_out", "last_share", "write_splits"]
