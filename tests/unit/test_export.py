"""`lift3d export`: committed roots written with the real writer and commit log, exported to LL3DA
and TGNN files, and the files read back the way those projects read them."""

from __future__ import annotations

import importlib.util
import io
import json
import os
import pickle
import pickletools
import shutil
import uuid
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.commits import CommitLog, batch_key
from pipeline.export import (
    ExportError,
    aligned_boxes,
    convert_scene,
    export,
    scan_name,
    subsample_indices,
)
from pipeline.storage import open_root
from pipeline.writer import scene_dir, write_index_part, write_run_json, write_scene
from tests.unit.test_writer import make_scene

CATEGORIES = [{"id": 1, "name": "person"}, {"id": 62, "name": "chair"}, {"id": 67, "name": "dining table"}]
# instance -> category id; its points get segment = that category's index in CATEGORIES
OBJECT_CATEGORY = {0: 62, 1: 1, 2: 67}
SEGMENT_OF = {c["id"]: i for i, c in enumerate(CATEGORIES)}


def labelled_scene(image_id: str, n: int = 400, seed: int = 0) -> dict:
    """The writer tests' scene with known labels: instances −1, 0, 1, 2 in turn, each instance's
    points carrying its category's segment, coord[:, 0] = the point's index (to find it again),
    and one boxes-only object (instance 3) that has no points."""
    scene = make_scene(image_id, n=n, seed=seed)
    instance = (np.arange(n) % 4 - 1).astype(np.int32)
    segment = np.array([SEGMENT_OF[OBJECT_CATEGORY[i]] if i >= 0 else -1 for i in instance], np.int32)
    scene["coord"][:, 0] = np.arange(n, dtype=np.float32)
    scene["instance"], scene["segment"] = instance, segment
    name = {c["id"]: c["name"] for c in CATEGORIES}
    scene["objects"] = [
        {"instance": i, "category_id": cid, "category": name[cid], "n_points": int((instance == i).sum())}
        for i, cid in OBJECT_CATEGORY.items()
    ] + [{"instance": 3, "category_id": 1, "category": "person", "n_points": 0, "box_method": "frustum"}]
    return scene


def committed_root(
    where, scenes: list[dict], uncommitted: list[dict] = (), source: dict | None = None, config_hash="0123456789abcdef"
):
    """A root as a run leaves it: run.json, the scenes, their index part and (last) the commit marker.
    `uncommitted` scenes get files and an index part but no marker (a task killed before committing)."""
    root = open_root(where)
    write_run_json(root, {"source": source or {"type": "folder", "path": "imgs"}}, config_hash, {})
    rows = [write_scene(root, s) for s in scenes]
    key = batch_key([s["image_id"] for s in scenes])
    write_index_part(root, rows, key)
    if uncommitted:
        write_index_part(
            root, [write_scene(root, s) for s in uncommitted], batch_key([s["image_id"] for s in uncommitted])
        )
    CommitLog(root).commit(key, [{"image_id": r["image_id"], "status": "ok"} for r in rows])
    return root


def manifest_source(tmp_path: Path, categories: list[dict]) -> dict:
    cats = tmp_path / "categories.json"
    cats.write_text(json.dumps({"categories": categories}))
    return {"type": "manifest", "path": str(tmp_path / "frames.jsonl"), "categories": str(cats)}


def scan_of(image_id: str) -> str:
    return scan_name(scene_dir(image_id))


def tree_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# ----------------------------------------------------------------------------- LL3DA
def test_masked_objects_without_points_are_not_called_boxes_only(tmp_path):
    """A polygon whose pixels were all filtered out was counted as a boxes-only frustum box and told to
    get a SAM mask (QA: every object of an all-polygon COCO file)."""
    scene = labelled_scene("coco/1.jpg", seed=1)
    scene["objects"].append({"instance": 4, "category_id": 1, "category": "person", "n_points": 0,
                             "box_method": "mask_points", "reason": "no points survived filtering"})  # fmt: skip
    committed_root(tmp_path / "run", [scene], source=manifest_source(tmp_path, CATEGORIES))
    s = export(str(tmp_path / "run"), str(tmp_path / "ll3da"), "ll3da")
    assert (s.pointless, s.pointless_masks, s.pointless_empty) == (1, 1, 0)
    assert "\n1 masked object(s) kept no point (filtered out, or their pixels went to overlapping masks" in s.line()
    assert s.line().count("so have no box or instance here") == 1
    if importlib.util.find_spec("torch"):  # tgnn has no boxes: its line does not speak of them
        t = export(str(tmp_path / "run"), str(tmp_path / "tgnn"), "tgnn")
        assert t.line().count("and so have no instance here") == 1 and "box or instance" not in t.line()


def test_boxes_whose_sam_mask_came_back_empty_are_not_told_to_get_one(tmp_path):
    """A run with a box_masks stage whose mask came back empty: the export told it to add the stage it had (QA)."""
    scene = labelled_scene("coco/1.jpg", seed=1)
    for o in scene["objects"]:
        if o.get("box_method") == "frustum":
            o["reason"] = "the box_masks stage (hf:sam) returned an empty mask"
    committed_root(tmp_path / "run", [scene], source=manifest_source(tmp_path, CATEGORIES))
    s = export(str(tmp_path / "run"), str(tmp_path / "ll3da"), "ll3da")
    assert (s.pointless, s.pointless_masks, s.pointless_empty) == (0, 0, 1)
    assert "\n1 object(s) got an empty mask from the box_masks stage" in s.line()
    assert "gives them masks" not in s.line()


def test_ll3da_layout_labels_and_boxes(tmp_path):
    scenes = [labelled_scene("coco/1.jpg", seed=1), labelled_scene("coco/2.jpg", n=100, seed=2)]
    committed_root(tmp_path / "run", scenes, source=manifest_source(tmp_path, CATEGORIES))
    s = export(str(tmp_path / "run"), str(tmp_path / "ll3da"), "ll3da")
    assert (s.exported, s.failed, s.points, s.boxes) == (2, {}, 500, 6)
    # ...and the boxes-only object of each scene has none, which the summary says (it was silent)
    assert s.pointless == 2 and "2 object(s) have no points of their own" in s.line() and "box_masks" in s.line()
    assert s.pointless_masks == 0 and "masked object" not in s.line()
    out = tmp_path / "ll3da"
    assert (out / "scans.txt").read_text() == "".join(f"{n}\n" for n in sorted(scan_of(x["image_id"]) for x in scenes))

    scene, scan = scenes[0], scan_of(scenes[0]["image_id"])
    vert = np.load(out / f"{scan}_aligned_vert.npy", allow_pickle=False)
    sem = np.load(out / f"{scan}_sem_label.npy", allow_pickle=False)
    ins = np.load(out / f"{scan}_ins_label.npy", allow_pickle=False)
    bbox = np.load(out / f"{scan}_aligned_bbox.npy", allow_pickle=False)
    assert vert.shape == (400, 9) and vert.dtype == np.float32  # under the 50 000 default: every point
    np.testing.assert_array_equal(vert[:, 0:3], scene["coord"])
    np.testing.assert_array_equal(vert[:, 3:6], scene["color"].astype(np.float32))  # 0-255 as float
    np.testing.assert_array_equal(vert[:, 6:9], scene["normal"])
    assert sem.dtype.kind == "i" and ins.dtype.kind == "i"
    np.testing.assert_array_equal(sem, scene["segment"] + 1)  # 0 = unannotated
    np.testing.assert_array_equal(ins, scene["instance"] + 1)  # 0 = none
    assert sem.min() == 0 and ins.min() == 0

    # One row per instance with points (the boxes-only instance 3 has none), ascending.
    assert bbox.shape == (3, 8) and bbox.dtype == np.float32
    for row, inst in zip(bbox, [0, 1, 2], strict=True):
        pts = scene["coord"][scene["instance"] == inst].astype(np.float64)
        lo, hi = pts.min(0), pts.max(0)
        np.testing.assert_allclose(row[0:3], (lo + hi) / 2, rtol=1e-6)
        np.testing.assert_allclose(row[3:6], hi - lo, rtol=1e-6)
        assert row[6] == SEGMENT_OF[OBJECT_CATEGORY[inst]] + 1  # the same label as its points' sem label
        assert row[7] == inst  # object_id = ins_label - 1, as upstream's obj_id - 1
        assert set(sem[ins == inst + 1]) == {row[6]}

    labels = json.loads((out / "labels.json").read_text())
    assert labels["source"].startswith("the run's category table")
    assert labels["labels"] == [
        {"label": i + 1, "segment": i, "category_id": c["id"], "name": c["name"]} for i, c in enumerate(CATEGORIES)
    ]


def test_scans_with_more_boxes_than_ll3da_loads_are_named(tmp_path):
    # LL3DA's ScanNetBaseDataset copies a scan's boxes into np.zeros((max_num_obj, 6)) with max_num_obj = 128
    # (Open3DA/LL3DA datasets/scannet_base_dataset.py, DatasetConfig and _get_scan_data): 129 boxes or more
    # raise a broadcast error there, so the export must say which scans those are.
    crowded = labelled_scene("many/objects", n=400, seed=3)
    instance = (np.arange(400) % 131 - 1).astype(np.int32)  # -1 and 130 instances with points
    crowded["instance"], crowded["segment"] = instance, np.where(instance >= 0, 0, -1).astype(np.int32)
    crowded["objects"] = [{"instance": i, "category_id": 1, "category": "person"} for i in range(130)]
    just_fits = labelled_scene("few/objects", n=400, seed=4)
    instance = (np.arange(400) % 129 - 1).astype(np.int32)  # 128 instances: LL3DA's limit, which loads
    just_fits["instance"], just_fits["segment"] = instance, np.where(instance >= 0, 0, -1).astype(np.int32)
    just_fits["objects"] = [{"instance": i, "category_id": 1, "category": "person"} for i in range(128)]
    committed_root(tmp_path / "run", [crowded, just_fits])
    s = export(str(tmp_path / "run"), str(tmp_path / "ll3da"), "ll3da")
    assert s.exported == 2 and s.boxes == 258
    bbox = np.load(tmp_path / "ll3da" / f"{scan_of('many/objects')}_aligned_bbox.npy")
    assert len(bbox) == 130  # every box is kept: the note says what to change upstream
    [note] = [n for n in s.notes if "128" in n]
    assert note.startswith("1 scan(s) have more than 128 boxes") and scan_of("many/objects") in note
    assert scan_of("few/objects") not in note
    # tgnn has no boxes: no such note
    t = export(str(tmp_path / "run"), str(tmp_path / "tgnn"), "tgnn")
    assert not [n for n in t.notes if "128" in n]


def test_subsampling_is_aligned_capped_and_deterministic(tmp_path):
    scenes = [labelled_scene(f"big/{i}", n=3000, seed=i) for i in range(2)]
    committed_root(tmp_path / "run", scenes)
    a = export(str(tmp_path / "run"), str(tmp_path / "a"), "ll3da", max_points=1000)
    assert a.exported == 2 and a.points == 2000
    scene, scan = scenes[0], scan_of(scenes[0]["image_id"])
    vert = np.load(tmp_path / "a" / f"{scan}_aligned_vert.npy")
    sem = np.load(tmp_path / "a" / f"{scan}_sem_label.npy")
    ins = np.load(tmp_path / "a" / f"{scan}_ins_label.npy")
    assert len(vert) == len(sem) == len(ins) == 1000
    idx = vert[:, 0].astype(np.int64)  # coord x is the original point's index
    assert len(np.unique(idx)) == 1000 and np.all(np.diff(idx) > 0)  # without replacement, in point order
    np.testing.assert_array_equal(vert[:, 3:6], scene["color"][idx])
    np.testing.assert_array_equal(vert[:, 6:9], scene["normal"][idx])
    np.testing.assert_array_equal(sem, scene["segment"][idx] + 1)
    np.testing.assert_array_equal(ins, scene["instance"][idx] + 1)
    # Boxes come from every point of the object, before subsampling (upstream's order).
    bbox = np.load(tmp_path / "a" / f"{scan}_aligned_bbox.npy")
    np.testing.assert_array_equal(bbox, aligned_boxes(scene["coord"], scene["segment"], scene["instance"]))

    # Same bytes on a rerun into another folder and over the first one.
    export(str(tmp_path / "run"), str(tmp_path / "b"), "ll3da", max_points=1000)
    first = tree_bytes(tmp_path / "a")
    assert tree_bytes(tmp_path / "b") == first
    export(str(tmp_path / "run"), str(tmp_path / "a"), "ll3da", max_points=1000, workers=1)
    assert tree_bytes(tmp_path / "a") == first

    keep = subsample_indices(3000, 1000, "big/0")
    np.testing.assert_array_equal(keep, idx)
    assert not np.array_equal(keep, subsample_indices(3000, 1000, "big/1"))  # seeded by the image id
    assert subsample_indices(3000, 0, "x") is None and subsample_indices(3000, 3000, "x") is None


def test_convert_scene_refuses_scenes_that_break_the_contract():
    scene = labelled_scene("x", n=8)
    scene["segment"] = scene["segment"][:5]
    with pytest.raises(ValueError, match="segment has 5 points"):
        convert_scene(scene, "ll3da")
    scene = labelled_scene("x", n=8)
    scene["instance"][0] = -7
    with pytest.raises(ValueError, match="below -1"):
        convert_scene(scene, "tgnn")


# ----------------------------------------------------------------------------- TGNN
class _NoStorageUnpickler(pickle.Unpickler):
    """A plain unpickler that fails on any torch storage (persistent id): the object must be numpy only."""

    def persistent_load(self, pid):
        raise AssertionError(f"unexpected torch storage {pid!r}")


def test_split_lists_hold_the_images_splits_puts_on_each_side(tmp_path):
    """QA: an export carried no train/val split, so LL3DA and TGNN users split by hand, unlike Pointcept's
    `lift3d splits`. --val (or the root's last split's share) writes scans_train.txt / scans_val.txt with each
    image on the side held_out puts it; --val 0 removes them; an empty side is said."""
    from pipeline.splits import held_out, write_splits

    done = [labelled_scene(f"coco/{i}.jpg", n=20, seed=i) for i in range(12)]
    committed_root(tmp_path / "run", done)
    out = tmp_path / "out"
    s = export(str(tmp_path / "run"), str(out), "ll3da")
    assert not (out / "scans_train.txt").exists() and not any("scans_train" in n for n in s.notes)  # no share
    write_splits(str(tmp_path / "run"), val=0.4)
    pointcept_val = json.loads((tmp_path / "run/splits/val.json").read_text())
    s = export(str(tmp_path / "run"), str(out), "ll3da")  # the root's share
    train = (out / "scans_train.txt").read_text().split()
    val = (out / "scans_val.txt").read_text().split()
    scans = (out / "scans.txt").read_text().split()
    assert sorted(train + val) == scans and not set(train) & set(val) and train == sorted(train) and val
    want_val = sorted(scan_of(d["image_id"]) for d in done if held_out(d["image_id"], 0.4))
    assert val == want_val == sorted(p.rsplit("/", 1)[-1] for p in pointcept_val)  # the same images as Pointcept's
    assert f"scans_train.txt: {len(train)} scans, scans_val.txt: {len(val)} (--val 0.4, the share of" in s.notes[-1]
    assert json.loads((out / "labels.json").read_text())["val"] == 0.4
    (tmp_path / "run/splits/share.json").unlink()  # the root's share gone: this folder's last one (review)
    s = export(str(tmp_path / "run"), str(out), "ll3da")
    assert (out / "scans_val.txt").read_text().split() == val
    assert "(--val 0.4, the share of this folder's last export:" in s.notes[-1]
    doc = json.loads((out / "labels.json").read_text())
    del doc["val"]  # a --val export from before labels.json kept its share: a plain re-export cannot know it
    (out / "labels.json").write_text(json.dumps(doc))
    s = export(str(tmp_path / "run"), str(out), "ll3da")
    assert not (out / "scans_train.txt").exists()
    assert any(
        "(no --val, and neither splits/share.json nor this folder's labels.json gives a share)" in n for n in s.notes
    )
    export(str(tmp_path / "run"), str(out), "ll3da", val=0.4)
    s = export(str(tmp_path / "run"), str(out), "ll3da", val=0.0)
    assert not (out / "scans_train.txt").exists() and not (out / "scans_val.txt").exists()
    assert "removed scans_train.txt and scans_val.txt of an earlier export's split (--val 0 now)" in s.notes
    assert not (out / "scans_train.txt").exists()
    export(str(tmp_path / "run"), str(out), "ll3da", val=0.4)
    s = export(str(tmp_path / "run"), str(out), "ll3da", val=0.001, limit=1)  # a side would be empty: no lists
    assert (
        "no split lists written: scans_val.txt would list no scan of these 1 (--val 0.001); choose another --val"
        in s.notes
    )
    assert "removed scans_train.txt and scans_val.txt of an earlier export's split (a side would be empty)" in s.notes
    assert not (out / "scans_train.txt").exists() and not (out / "scans_val.txt").exists()
    with pytest.raises(ExportError, match=r"--val must be in \[0, 1\), got 1.0"):
        export(str(tmp_path / "run"), str(out), "ll3da", val=1.0)
    res = CliRunner().invoke(
        app, ["export", str(tmp_path / "run"), "--format", "ll3da", "--out", str(out), "--val", "0.5"]
    )
    assert res.exit_code == 0 and "note: scans_train.txt: " in res.output, res.output


def test_tgnn_export_says_when_the_stock_loader_would_merge_scans(tmp_path):
    """QA: TGNN keys a scan by the 12 characters from the first `scene` in its path, so scans without one
    (coco/…) share a key and overwrite each other in its loader: the export says so, and says nothing
    where the keys differ."""
    pytest.importorskip("torch")
    committed_root(tmp_path / "coco", [labelled_scene(f"coco/{i}.jpg", n=20, seed=i) for i in range(3)])
    s = export(str(tmp_path / "coco"), str(tmp_path / "o1"), "tgnn")
    assert s.exported == 3
    assert [n for n in s.notes if "TGNN's stock loader" in n] == [
        "TGNN's stock loader keys a scan by the 12 characters from the first `scene` in its path: these 3 "
        "scans give 1 key(s), and scans of one key overwrite each other; point a dataset subclass at scans.txt and "
        "labels.json (docs/conventions.md, Export)"
    ]
    named = [labelled_scene(f"scene{i:04d}_00", n=20, seed=i) for i in range(3)]
    committed_root(tmp_path / "scannet", named)
    s = export(str(tmp_path / "scannet"), str(tmp_path / "o2"), "tgnn")
    assert s.exported == 3 and not any("TGNN's stock loader" in n for n in s.notes)


def test_tgnn_export_names_the_scans_its_stock_training_would_stop_on(tmp_path):
    """QA: TGNN's loader reads instance - 1 (instance_seg/data.py), dropping instance 0; its
    DiscriminativeLoss fails on a scene with fewer than 2 instances left and its centre loss is NaN on one
    with none outside segments 0 and 1 (loss.py, unet_ins.py): a COCO image with one or two objects does
    that. The export names such scans."""
    from pipeline.export import tgnn_unfit

    none = -100
    assert tgnn_unfit(np.array([0, 1, 2]), np.array([0, 1, 2])) is None
    assert tgnn_unfit(np.array([0, 2]), np.array([0, 1])) == "pairs"  # instance 0 is dropped: one left
    assert tgnn_unfit(np.array([none, none]), np.array([none, none])) == "pairs"
    assert tgnn_unfit(np.array([5, 0, 1]), np.array([0, 1, 2])) == "centre"  # the two left are segments 0, 1
    assert tgnn_unfit(np.array([5, 0, none]), np.array([0, 1, 2])) is None  # no category: not left out there
    pytest.importorskip("torch")
    fit = labelled_scene("fit", n=40)
    one = labelled_scene("one", n=40, seed=1)
    one["instance"][one["instance"] == 2] = -1  # instances 0 and 1: one left after the shift
    one["segment"][one["instance"] < 0] = -1
    walls = labelled_scene("walls", n=40, seed=2)
    walls["segment"][walls["instance"] == 2] = 1  # the instances left are all segment 0 or 1
    committed_root(tmp_path / "run", [fit, one, walls])
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "tgnn")
    assert s.exported == 3
    assert [n for n in s.notes if "TGNN's stock instance training" in n] == [
        "2 scan(s) would stop TGNN's stock instance training (its loader reads instance - 1, dropping instance "
        f"0): 1 keep fewer than 2 instances, where its DiscriminativeLoss fails (e.g. {scan_of('one')}); 1 keep "
        f"none outside segments 0 and 1, where its centre loss is NaN (e.g. {scan_of('walls')}); leave them out "
        "of its training list, or shift the instances in a dataset subclass"
    ]
    assert not any("TGNN" in n for n in export(str(tmp_path / "run"), str(tmp_path / "ll"), "ll3da").notes)


def test_tgnn_tuple_reads_back_centred_with_ignore_labels():
    torch = pytest.importorskip("torch")
    # memory:// roots: the export goes through Root for reading and writing alike.
    scene = labelled_scene("coco/7.jpg", n=300, seed=7)
    base = f"memory://lift3d-export-{uuid.uuid4().hex}"
    root = committed_root(f"{base}/run", [scene])
    s = export(root, f"{base}/tgnn", "tgnn")
    assert s.exported == 1 and s.points == 300
    out = open_root(f"{base}/tgnn")
    blob = out.read_bytes(f"{scan_of('coco/7.jpg')}.pth")

    coords, colors, sem, ins = torch.load(io.BytesIO(blob), weights_only=False)
    assert all(isinstance(a, np.ndarray) for a in (coords, colors, sem, ins))
    assert coords.shape == colors.shape == (300, 3) and coords.dtype == colors.dtype == np.float32
    xyz = scene["coord"].astype(np.float64)
    np.testing.assert_allclose(coords, xyz - xyz.mean(0), atol=1e-4)
    np.testing.assert_allclose(coords.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(colors, scene["color"] / 127.5 - 1, atol=1e-6)
    assert colors.min() >= -1 and colors.max() <= 1
    np.testing.assert_array_equal(sem, np.where(scene["segment"] >= 0, scene["segment"], -100))
    np.testing.assert_array_equal(ins, np.where(scene["instance"] >= 0, scene["instance"], -100))
    assert set(np.unique(ins)) == {-100, 0, 1, 2}
    coords[0] = 0  # writable, as the upstream loaders' in-place edits need

    # torch >= 2.6's default (weights_only=True) refuses numpy arrays unless they are allowed.
    with pytest.raises(Exception, match="[Ww]eights only"):
        torch.load(io.BytesIO(blob))
    with torch.serialization.safe_globals([np.ndarray, bytearray]):
        assert np.array_equal(torch.load(io.BytesIO(blob))[3], ins)
    # TGNN pins torch 1.4.0 (hanhung/TGNN README.md, "conda install pytorch==1.4.0"). torch < 1.6 reads only
    # torch's legacy format and raises "is a zip archive (did you mean to use torch.jit.load()?)" on the zip
    # one that torch >= 1.6 writes by default (pytorch/pytorch#43766). The legacy stream, as torch 1.4's
    # _legacy_load reads it: pickles of the magic number, the protocol version (1001), sys_info, the object
    # (storages as persistent ids: none here) and the list of storage keys, then the storages' bytes.
    assert not zipfile.is_zipfile(io.BytesIO(blob))
    f = io.BytesIO(blob)
    assert pickle.load(f) == 0x1950A86A20F9469CFC6C and pickle.load(f) == 1001
    assert pickle.load(f)["little_endian"] is True
    start = f.tell()
    loaded = _NoStorageUnpickler(f).load()
    pkl = blob[start : f.tell()]
    assert pickle.load(f) == [] and f.read() == b""  # no storages follow
    for a, b in zip(loaded, torch.load(io.BytesIO(blob), weights_only=False), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # Only globals numpy 1.x has too: no numpy._core (numpy 2's default reduction).
    names = {arg for op, arg, _ in pickletools.genops(pkl) if op.name in ("GLOBAL", "STACK_GLOBAL")}
    assert names == {"numpy ndarray", "__builtin__ bytearray", "_codecs encode"}
    out.fs.rm(base.replace("memory://", "/"), recursive=True)


# ----------------------------------------------------------------------------- which scenes
def test_only_committed_scenes_and_a_broken_scene_does_not_stop_the_rest(tmp_path):
    good = [labelled_scene(f"d/{i}", n=50, seed=i) for i in range(3)]
    killed = [labelled_scene("d/killed", n=50, seed=9)]
    root = committed_root(tmp_path / "run", good, uncommitted=killed)
    root.write_bytes_atomic(f"{scene_dir('d/1')}/coord.npy", b"not an npy file")
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "ll3da", workers=2)
    assert s.exported == 2 and list(s.failed) == ["d/1"] and "ValueError" in s.failed["d/1"]
    assert (tmp_path / "out" / "scans.txt").read_text().split() == sorted([scan_of("d/0"), scan_of("d/2")])
    names = {p.name for p in (tmp_path / "out").iterdir()}
    assert not any(scan_of("d/killed") in n or scan_of("d/1") in n for n in names)

    s = export(str(tmp_path / "run"), str(tmp_path / "one"), "ll3da", limit=1)  # first by image id
    assert s.exported == 1 and (tmp_path / "one" / "scans.txt").read_text() == f"{scan_of('d/0')}\n"
    root.write_bytes_atomic(f"{scene_dir('d/2')}/objects.json", b"[{")  # torn: the failure names the file
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "ll3da", workers=2)
    assert s.failed["d/2"].startswith(f"ValueError: {scene_dir('d/2')}/objects.json is not readable JSON")


def test_labels_from_the_scenes_when_the_run_table_is_missing_or_contradicts_them(tmp_path):
    committed_root(tmp_path / "run", [labelled_scene("a", n=40)])  # folder source: no category table
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "ll3da")
    doc = json.loads((tmp_path / "out" / "labels.json").read_text())
    assert doc["source"] == "the exported scenes' objects.json" and any("only the categories" in n for n in s.notes)
    assert [(e["label"], e["category_id"], e["name"]) for e in doc["labels"]] == [
        (1, 1, "person"),
        (2, 62, "chair"),
        (3, 67, "dining table"),
    ]
    swapped = [CATEGORIES[1], CATEGORIES[0], CATEGORIES[2]]  # a table file edited since the run
    committed_root(tmp_path / "run2", [labelled_scene("a", n=40)], source=manifest_source(tmp_path, swapped))
    s = export(str(tmp_path / "run2"), str(tmp_path / "out2"), "ll3da")
    assert any("disagrees" in n for n in s.notes)
    doc2 = json.loads((tmp_path / "out2" / "labels.json").read_text())
    assert doc2["labels"] == doc["labels"]


def test_labels_from_the_table_the_root_keeps(tmp_path):
    """A run stores its category table in the root (categories.json); that one wins over the source
    file run.json names, which may be gone or elsewhere by the time of the export."""
    from pipeline.writer import write_categories

    extra = {"id": 90, "name": "toothbrush"}  # in the table, on no point of the exported scenes
    root = committed_root(tmp_path / "run", [labelled_scene("a", n=40)], source=manifest_source(tmp_path, []))
    write_categories(root, [*CATEGORIES, extra])
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "ll3da")
    doc = json.loads((tmp_path / "out" / "labels.json").read_text())
    assert doc["source"].endswith("categories.json)") and not s.notes
    assert [(e["label"], e["category_id"]) for e in doc["labels"]] == [(1, 1), (2, 62), (3, 67), (4, 90)]


def test_a_broken_root_table_is_noted_and_the_export_completes(tmp_path):
    root = committed_root(tmp_path / "run", [labelled_scene("a", n=40)])
    root.write_bytes_atomic("categories.json", b"{torn")
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "ll3da")
    assert s.exported == 1 and any("categories.json is unreadable" in n for n in s.notes)
    assert (tmp_path / "out" / "scans.txt").is_file() and (tmp_path / "out" / "labels.json").is_file()


def test_export_refusals(tmp_path):
    root = committed_root(tmp_path / "run", [labelled_scene("a", n=10)])
    for out, what in [(tmp_path / "run", "run root itself"), (tmp_path / "run/scenes/x", "scenes/")]:
        with pytest.raises(ExportError, match=what):
            export(str(tmp_path / "run"), str(out), "ll3da")
    with pytest.raises(ExportError, match="--out /proc/lift3d-x: cannot create it"):  # not a failure per scene
        export(str(tmp_path / "run"), "/proc/lift3d-x", "ll3da")
    with pytest.raises(ExportError, match="nothing: no such folder"):
        export(str(tmp_path / "nothing"), str(tmp_path / "o"), "ll3da")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match="empty holds no lift3d run \\(no run.json\\)"):
        export(str(tmp_path / "empty"), str(tmp_path / "o"), "ll3da")
    (tmp_path / "rep.json").write_text("{}")
    with pytest.raises(ExportError, match=r"^--out: .*rep.json is a file, not a folder"):  # not "root …" (QA)
        export(str(tmp_path / "run"), str(tmp_path / "rep.json"), "ll3da")
    # Another run's root (QA: the scans went flat beside its run.json), whichever format.
    committed_root(tmp_path / "other", [labelled_scene("b", n=10)])
    for fmt in ("ll3da", "tgnn"):
        with pytest.raises(ExportError, match=r"other is the output root of a lift3d run \(it holds run.json\)"):
            export(str(tmp_path / "run"), str(tmp_path / "other"), fmt)
    with pytest.raises(ExportError, match="run root itself: pick another folder \\(e.g. .*/run/export_tgnn\\)"):
        export(str(tmp_path / "run"), str(tmp_path / "run"), "tgnn")
    root.remove_many(root.list("_commits"))  # the scenes are there but not committed
    with pytest.raises(ExportError, match="no committed scenes"):
        export(str(tmp_path / "run"), str(tmp_path / "o"), "tgnn")
    assert not (tmp_path / "o").exists()


def test_an_export_of_another_root_in_out_is_kept_not_replaced(tmp_path):
    """QA: exporting a second root into the folder of a first's export removed the first's scans (as stale,
    with a note that blamed a smaller --limit) and replaced its labels. labels.json names the root it came
    from; the same root exports there again, another is refused; an export written before labels.json
    named its root is taken as this root's."""
    committed_root(tmp_path / "one", [labelled_scene("a", n=20)], config_hash="1111111111111111")
    committed_root(tmp_path / "two", [labelled_scene("b", n=20)], config_hash="2222222222222222")
    out = tmp_path / "out"
    assert export(str(tmp_path / "one"), str(out), "ll3da").exported == 1
    doc = json.loads((out / "labels.json").read_text())
    run = json.loads((tmp_path / "one" / "run.json").read_text())
    assert doc["exported_from"] == {
        "root": str(tmp_path / "one"),
        "config_hash": "1111111111111111",
        "created_at": run["created_at"],
        "root_id": run["root_id"],
    }
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(ExportError, match=r"holds an export of another run root \(.*/one, as its labels.json says\)"):
        export(str(tmp_path / "two"), str(out), "ll3da")
    assert sorted(p.name for p in out.iterdir()) == before  # nothing written or removed
    assert export(str(tmp_path / "one"), str(out), "ll3da").exported == 1  # the same root: again
    (tmp_path / "moved").mkdir()
    (tmp_path / "one").rename(tmp_path / "moved" / "one")  # moved, still the same root
    assert export(str(tmp_path / "moved" / "one"), str(out), "ll3da").exported == 1
    del doc["exported_from"]  # an export before labels.json named its root
    (out / "labels.json").write_text(json.dumps(doc))
    s = export(str(tmp_path / "two"), str(out), "ll3da")
    assert s.exported == 1 and any("removed the files of 1 scan(s)" in n for n in s.notes)


def test_an_out_holding_files_no_export_wrote_is_refused_and_left_as_it_was(tmp_path):
    """QA: an LL3DA data folder (its own scans.txt, scene0000_00_*.npy) as --out: its scans.txt was taken for
    an earlier export's list and every file of the scans it named removed; a labels.json of one's own was
    replaced. Both are refused now, nothing there touched; so is an export of another format into an
    export's folder (labels.json names its format), whose files the second format's list would have mixed."""
    committed_root(tmp_path / "run", [labelled_scene("a", n=20)])
    theirs = tmp_path / "scannet_data"
    theirs.mkdir()
    (theirs / "scans.txt").write_text("scene0000_00\n")
    for suffix in ("_aligned_vert.npy", "_sem_label.npy", "_ins_label.npy", "_aligned_bbox.npy", ".pth"):
        (theirs / f"scene0000_00{suffix}").write_bytes(b"theirs")
    before = {p.name: p.read_bytes() for p in theirs.iterdir()}
    with pytest.raises(ExportError, match=r"holds a scans.txt but no labels.json: not a lift3d export"):
        export(str(tmp_path / "run"), str(theirs), "ll3da", limit=1)
    (theirs / "labels.json").write_text(json.dumps({"labels": ["mine"]}))
    before["labels.json"] = (theirs / "labels.json").read_bytes()
    for fmt in ("ll3da", "tgnn"):
        with pytest.raises(ExportError, match="holds a labels.json that no lift3d export wrote"):
            export(str(tmp_path / "run"), str(theirs), fmt)
    assert {p.name: p.read_bytes() for p in theirs.iterdir()} == before

    out = tmp_path / "out"
    assert export(str(tmp_path / "run"), str(out), "ll3da").exported == 1
    assert json.loads((out / "labels.json").read_text())["format"] == "ll3da"
    mine = sorted(p.name for p in out.iterdir())
    with pytest.raises(ExportError, match=r"holds a --format ll3da export .*export --format tgnn into a folder"):
        export(str(tmp_path / "run"), str(out), "tgnn")
    assert sorted(p.name for p in out.iterdir()) == mine
    doc = json.loads((out / "labels.json").read_text())
    del doc["format"]  # an export before labels.json named its format: known by its files (review)
    (out / "labels.json").write_text(json.dumps(doc))
    with pytest.raises(ExportError, match=r"holds a --format ll3da export \(its labels.json or files say so\)"):
        export(str(tmp_path / "run"), str(out), "tgnn")
    assert export(str(tmp_path / "run"), str(out), "ll3da").exported == 1
    (out / "labels.json").unlink()  # lift3d's own export, its labels.json lost: says how to go on
    with pytest.raises(ExportError, match=r"or one cut short.*if the folder is lift3d's, remove its scans.txt"):
        export(str(tmp_path / "run"), str(out), "ll3da")


def test_roots_of_one_config_made_in_the_same_second_are_two_roots_to_an_export(tmp_path):
    """An export's source was named by config hash and creation time (to the second): two roots of one
    config started together (two shards of a dataset) were one root, and the second's export removed
    the first's scans as stale. run.json's root_id tells them apart; a root from before it had one is
    judged as before."""
    committed_root(tmp_path / "one", [labelled_scene("a", n=20)])
    committed_root(tmp_path / "two", [labelled_scene("b", n=20)])
    one, two = (json.loads((tmp_path / r / "run.json").read_text()) for r in ("one", "two"))
    two["created_at"] = one["created_at"]  # the same second, whatever the clock did here
    (tmp_path / "two" / "run.json").write_text(json.dumps(two))
    assert one["config_hash"] == two["config_hash"] and one["root_id"] != two["root_id"]
    out = tmp_path / "out"
    assert export(str(tmp_path / "one"), str(out), "ll3da").exported == 1
    with pytest.raises(ExportError, match="holds an export of another run root"):
        export(str(tmp_path / "two"), str(out), "ll3da")
    del two["root_id"]  # a root made before run.json named itself: hash and time alone
    (tmp_path / "two" / "run.json").write_text(json.dumps(two))
    assert export(str(tmp_path / "two"), str(out), "ll3da").exported == 1


def test_a_root_made_anew_at_the_same_path_is_named_as_such(tmp_path):
    """QA: a root removed and made again at its path got "holds an export of another run root (/x/kre)",
    naming the very path being exported."""
    committed_root(tmp_path / "kre", [labelled_scene("a", n=20)])
    out = tmp_path / "out"
    assert export(str(tmp_path / "kre"), str(out), "ll3da").exported == 1
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    shutil.rmtree(tmp_path / "kre")
    committed_root(tmp_path / "kre", [labelled_scene("b", n=20)])
    with pytest.raises(ExportError, match=f"holds an export of an earlier run root at {tmp_path / 'kre'} \\(made"):
        export(str(tmp_path / "kre"), str(out), "ll3da")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


# ----------------------------------------------------------------------------- CLI
runner = CliRunner()


def test_cli_help_and_a_run(tmp_path):
    pytest.importorskip("torch")
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "export" in res.output
    res = runner.invoke(app, ["export", "--help"])
    assert res.exit_code == 0
    for opt in ("--format", "--out", "--max-points", "--limit", "weights_only=False"):
        assert opt in res.output

    committed_root(tmp_path / "run", [labelled_scene("a", n=30), labelled_scene("b", n=30)])
    res = runner.invoke(app, ["export", str(tmp_path / "run"), "--format", "tgnn", "--out", str(tmp_path / "t")])
    assert res.exit_code == 0, res.output
    assert "exported 2 scene(s) as tgnn" in res.output and "0 failed" in res.output
    assert sorted(p.name for p in (tmp_path / "t").glob("*.pth")) == sorted(f"{scan_of(i)}.pth" for i in "ab")


def test_cli_errors_are_one_line_with_exit_2_and_failures_exit_1(tmp_path):
    res = runner.invoke(app, ["export", str(tmp_path / "none"), "--format", "ll3da", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and res.output.strip().endswith("none: no such folder")
    assert len(res.output.strip().splitlines()) == 1
    res = runner.invoke(app, ["export", str(tmp_path), "--format", "ply", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    root = committed_root(tmp_path / "run", [labelled_scene("a", n=10), labelled_scene("b", n=10)])
    root.write_bytes_atomic(f"{scene_dir('b')}/instance.npy", b"\x93NUMPY broken")
    res = runner.invoke(
        app, ["export", str(tmp_path / "run"), "--format", "ll3da", "--out", str(tmp_path / "o"), "--no-progress"]
    )
    assert res.exit_code == 1 and "1 failed" in res.output and "failed 'b':" in res.output


def test_the_label_note_of_a_root_with_an_empty_category_table_reads():
    """A root whose categories.json holds no category (an RGB-D run) printed
    "note: s3://…/categories.json; labels.json lists only …": the file where a reason belongs."""
    from collections import Counter

    from pipeline.export import label_table

    evidence = Counter({(1, 62, "chair"): 2})
    doc, notes = label_table(evidence, [], "s3://b/out/categories.json")
    assert notes == [
        "the run's category table (s3://b/out/categories.json) is empty; labels.json lists only the categories "
        "of the exported scenes' objects"
    ]
    assert [e["name"] for e in doc["labels"]] == ["chair"]
    _, notes = label_table(evidence, None, "the run's category table: none (a folder source)")
    assert notes[0].startswith("the run's category table: none (a folder source); labels.json lists only")


def test_a_smaller_export_removes_the_scans_an_earlier_one_wrote(tmp_path):
    """QA: `--limit 1` after a full export left the other scans beside a one-line scans.txt, and
    LL3DA's loader globs the folder. Only files named as an export names a listed scan are removed."""
    committed_root(tmp_path / "run", [labelled_scene(f"a/{k}", n=10, seed=k) for k in range(3)])
    out = tmp_path / "ll3da"
    export(str(tmp_path / "run"), str(out), "ll3da")
    (out / "mine.txt").write_text("the user's")
    s = export(str(tmp_path / "run"), str(out), "ll3da", limit=1)
    kept = scan_of("a/0")
    assert (out / "scans.txt").read_text() == f"{kept}\n"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"{kept}{x}" for x in ("_aligned_vert.npy", "_sem_label.npy", "_ins_label.npy", "_aligned_bbox.npy")]
        + ["labels.json", "mine.txt", "scans.txt"]
    )
    assert any("removed the files of 2 scan(s)" in n for n in s.notes)


def test_export_refuses_the_run_s_journal_and_split_folders(tmp_path):
    committed_root(tmp_path / "run", [labelled_scene("a", n=10)])
    for sub in ("_runs", "splits", "_crashes/x"):
        with pytest.raises(ExportError, match="inside the run's"):
            export(str(tmp_path / "run"), str(tmp_path / "run" / sub), "ll3da")


def test_committed_scenes_without_their_index_part_are_named_not_dropped_silently(tmp_path):
    """QA: a marker whose index part is missing (a partly copied root): status and a resumed run count
    its scenes as done, while export, report and splits read the index and left them out, exit 0."""
    from pipeline.report import format_report, report
    from pipeline.splits import write_splits

    root = committed_root(tmp_path / "run", [labelled_scene("a/1", n=10)])
    rows = [write_scene(root, labelled_scene(f"b/{k}", n=10, seed=k)) for k in range(2)]
    key = batch_key([r["image_id"] for r in rows])
    write_index_part(root, rows, key)
    CommitLog(root).commit(key, [{"image_id": r["image_id"], "status": "ok"} for r in rows])
    root.remove_many([p for p in root.list("index") if key in p])  # the second part did not arrive
    s = export(str(tmp_path / "run"), str(tmp_path / "out"), "ll3da")
    assert s.exported == 1 and any(
        n.startswith("2 lifted scene(s) have a commit marker but no index row") for n in s.notes
    )
    rep = report(str(tmp_path / "run"), progress=False)
    assert rep["unindexed_scenes"] == 2 and "note: 2 lifted scene(s)" in format_report(rep)
    with pytest.raises(ValueError, match="2 lifted scene.s. have a commit marker but no index row"):
        write_splits(str(tmp_path / "run"))


def test_an_older_root_s_10_hex_folders_export_and_split_where_the_index_says(tmp_path):
    """Scenes written before 20-hex folder names stay where they are: export reads each where the index
    says (its scan name that folder's), and splits lists a folder two ids shared (one scene overwrote the
    other, QA) once, with a note."""
    from pipeline.splits import write_splits
    from pipeline.writer import _scene_dir

    root = open_root(tmp_path / "old")
    write_run_json(root, {"source": {"type": "folder", "path": "imgs"}}, "0123456789abcdef", {})
    rows = [write_scene(root, labelled_scene(i, n=20)) for i in ("o/1", "o/2")]
    for row in rows:
        old = _scene_dir(row["image_id"], 10)
        os.makedirs(os.path.dirname(root.path(old)), exist_ok=True)
        os.rename(root.path(row["scene_dir"]), root.path(old))
        row["scene_dir"] = old
    key = batch_key(["o/1", "o/2"])
    write_index_part(root, rows, key)
    CommitLog(root).commit(key, [{"image_id": r["image_id"], "status": "ok"} for r in rows])
    s = export(str(tmp_path / "old"), str(tmp_path / "out"), "ll3da")
    assert s.exported == 2 and not s.failed
    scans = (tmp_path / "out" / "scans.txt").read_text().split()
    assert sorted(scans) == sorted(scan_name(r["scene_dir"]) for r in rows)
    rows[1]["scene_dir"] = rows[0]["scene_dir"]  # as two ids that shared a 10-hex name
    write_index_part(root, rows, key)
    notes: list[str] = []
    assert write_splits(str(tmp_path / "old"), val=0, notes=notes) == {"splits/all.json": 1}
    assert json.loads((tmp_path / "old" / "splits" / "all.json").read_text()) == [rows[0]["scene_dir"]]
    assert "1 committed scene folder(s) are named for more than one image id" in notes[0]
    s = export(str(tmp_path / "old"), str(tmp_path / "out2"), "ll3da", val=0.5)  # one scan, listed once (review)
    assert (tmp_path / "out2" / "scans.txt").read_text().split() == [scan_name(rows[0]["scene_dir"])]
    assert any(n.startswith("no split lists written: scans_") and "of these 1 (--val 0.5)" in n for n in s.notes)


def test_a_full_disk_at_the_export_s_lists_is_one_line_naming_the_file(tmp_path, monkeypatch):
    """A full disk while writing labels.json printed a bare "OSError: [Errno 28] No space left on device",
    and scans.txt could be left without the labels.json beside it (QA). labels.json goes first, and the
    command names what it could not write (exit 1). splits says the same of its files."""
    import errno

    from pipeline.storage import Root

    committed_root(tmp_path / "r", [labelled_scene("a", n=20)])
    real = Root.write_bytes_atomic

    def full(self, rel, data, *a, **k):
        if rel in ("labels.json", "splits/all.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, rel, data, *a, **k)

    monkeypatch.setattr(Root, "write_bytes_atomic", full)
    res = runner.invoke(app, ["export", str(tmp_path / "r"), "--format", "ll3da", "--out", str(tmp_path / "o")])
    assert res.exit_code == 1, res.output
    assert f"--out {tmp_path / 'o'}: cannot write labels.json (No space left on device); the 1 scans" in res.output
    assert not (tmp_path / "o" / "scans.txt").exists() and "Traceback" not in res.output
    monkeypatch.setattr(Root, "write_many_atomic", lambda self, files, *a, **k: full(self, next(iter(files)), b""))
    res = runner.invoke(app, ["splits", str(tmp_path / "r")])
    assert res.exit_code == 1 and "cannot write its split files (No space left on device)" in res.output, res.output
