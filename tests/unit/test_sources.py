"""Sources: folder (local and memory://), manifest paths, COCO rows."""

import json

import fsspec
import pytest

from pipeline.config import CocoSource, FolderSource, ManifestSource
from pipeline.sources import SourceError, coco_rows, fetch_batch, folder_rows, manifest_rows


def test_folder_source_local_and_memory(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    for name in ("x.JPG", "a/y.png", "a/b/z.webp", "notes.txt"):
        (tmp_path / name).write_bytes(b"img")
    rows = folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table.to_pylist()
    assert [r["image_id"] for r in rows] == ["ds/a/b/z.webp", "ds/a/y.png", "ds/x.JPG"]
    assert rows[2]["uri"] == f"{tmp_path}/x.JPG"
    fs = fsspec.filesystem("memory")
    fs.pipe("/bucket/imgs/q.jpg", b"1")
    fs.pipe("/bucket/imgs/sub/r.png", b"2")
    rows = folder_rows(FolderSource(path="memory://bucket/imgs")).table.to_pylist()
    assert [r["image_id"] for r in rows] == ["imgs/q.jpg", "imgs/sub/r.png"]
    batch = {k: [r[k] for r in rows] for k in rows[0]}
    out = fetch_batch(batch)
    assert list(out["image_bytes"]) == [b"1", b"2"] and list(out["error"]) == ["", ""]
    with pytest.raises(SourceError, match="not a folder"):
        folder_rows(FolderSource(path=str(tmp_path / "nope")))


def test_manifest_paths_are_relative_to_the_manifest_and_dups_flagged(tmp_path):
    rows = [
        {"image": "rgb/1.png", "depth": "d/1.png", "depth_scale": 1000, "K": [1, 1, 0, 0]},
        {"image": "rgb/1.png"},
        {"depth": "x"},
    ]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert t[0]["uri"] == f"{tmp_path}/rgb/1.png"
    assert json.loads(t[0]["meta"])["depth"] == f"{tmp_path}/d/1.png"
    assert "more than once" in t[1]["error"] and "no `image`" in t[2]["error"]


def test_coco_orphans_and_missing_file_names(tmp_path):
    coco = {
        "images": [{"id": 1, "file_name": "a.jpg"}, {"id": 2}],
        "annotations": [{"id": 1, "image_id": 1, "bbox": [0, 0, 1, 1]}, {"id": 2, "image_id": 9, "bbox": [0, 0, 1, 1]}],
        "categories": [{"id": 1, "name": "x"}],
    }
    (tmp_path / "c.json").write_text(json.dumps(coco))
    src = coco_rows(CocoSource(annotations=str(tmp_path / "c.json"), images=str(tmp_path)))
    rows = src.table.to_pylist()
    assert len(json.loads(rows[0]["annotations"])) == 1 and "no file_name" in rows[1]["error"]
    assert src.orphan_annotations == 1 and src.categories == [{"id": 1, "name": "x"}]
