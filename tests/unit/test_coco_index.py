"""`lift3d index` (pipeline.coco_index): the streamed Parquet index gives exactly coco_rows' rows."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline import coco_index
from pipeline.coco_index import build_index, index_rows, list_shards, read_index
from pipeline.config import CocoSource
from pipeline.sources import ROW_SCHEMA, SourceError, coco_rows

SHARED = Path(os.environ.get("LIFT3D_SHARED_DATA") or Path(__file__).resolve().parents[2].parent / "shared" / "data")
REAL_JSONS = [
    "coco_panopticapi_sample/sample_data/panoptic_coco_detection_format.json",  # 2 images, 50 RLE anns
    "mmpose_coco_tests/test_coco.json",  # 4 images, 14 keypoint anns
    "coco_hf_transformers_39769/instances_39769_wrapped.json",  # 1 image, 6 polygon anns
]


def _real(rel: str) -> Path:
    path = SHARED / rel
    if not path.exists():
        pytest.skip(f"shared data absent: {path}")
    return path


def _by_id(rows) -> dict[str, dict]:
    """Rows keyed by image_id, with the JSON columns parsed (key order and float text don't matter)."""
    out = {}
    for r in rows.table.to_pylist():
        r["annotations"] = json.loads(r["annotations"])
        r["meta"] = json.loads(r["meta"])
        out[r["image_id"]] = r
    return out


def _assert_same_as_coco_rows(
    json_path: Path, index_dir: str, images: str = "/data/imgs", dataset=None, orphans: int | None = None
) -> None:
    """Same rows, categories and orphan count as coco_rows (``orphans``: the count expected instead)."""
    got = index_rows(index_dir)
    want = coco_rows(CocoSource(annotations=str(json_path), images=images, dataset=dataset))
    g, w = _by_id(got), _by_id(want)
    assert list(g) and sorted(g) == sorted(w)
    for image_id in w:
        assert g[image_id] == w[image_id], image_id
    assert got.categories == want.categories
    want_orphans = want.orphan_annotations if orphans is None else orphans  # type: ignore[attr-defined]
    assert got.orphan_annotations == want_orphans  # type: ignore[attr-defined]
    assert got.table.schema.equals(ROW_SCHEMA)


def _reorder(src: Path, dst: Path, keys: list[str]) -> Path:
    data = json.loads(src.read_text())
    ordered = {k: data[k] for k in keys if k in data} | {k: v for k, v in data.items() if k not in keys}
    dst.write_text(json.dumps(ordered))
    return dst


@pytest.mark.parametrize("rel", REAL_JSONS)
@pytest.mark.parametrize("shard_images", [2, 100_000])
def test_real_coco_files_match_coco_rows(rel, shard_images, tmp_path):
    path = _real(rel)
    index = build_index(str(path), "/data/imgs", str(tmp_path / "idx"), shard_images=shard_images, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"))
    ref = json.loads(path.read_text())
    n = len(ref["images"])
    assert index["counts"]["images"] == n
    assert index["counts"]["annotations"] == len(ref["annotations"])
    assert index["counts"]["shards"] == -(-n // shard_images) == len(list_shards(str(tmp_path / "idx")))
    assert sum(s["annotations"] for s in index["shards"]) == len(ref["annotations"])


@pytest.mark.parametrize("rel", REAL_JSONS[:2])
def test_annotations_before_images(rel, tmp_path):
    """Top-level keys annotations → categories → images: one parse, annotations routed from the spill."""
    path = _reorder(_real(rel), tmp_path / "reordered.json", ["annotations", "categories", "images"])
    assert list(json.loads(path.read_text()))[:3] == ["annotations", "categories", "images"]
    build_index(str(path), "/data/imgs", str(tmp_path / "idx"), shard_images=2, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"))


HOSTILE = {
    "info": {"images": "not this one", "annotations": [{"image_id": 1}]},
    "images": [
        {"id": 1, "file_name": "a.jpg", "width": 4, "height": 3},  # row 0
        {"id": 2, "file_name": "/etc/passwd"},  # row 1: absolute
        {"id": 3, "file_name": "../up.jpg"},  # row 2: escapes
        {"id": 4},  # row 3: no file_name
        {"id": 1, "file_name": "again.jpg"},  # row 4: duplicate id (another shard when shard_images <= 4)
        "not a dict",
        {"file_name": "no-id.jpg"},
        {"id": "7", "file_name": "s7.jpg"},  # row 5
        {"id": 7, "file_name": "i7.jpg"},  # row 6: same image_id text as row 5 -> #dup6
        {"id": "abc", "file_name": "sub/x.png"},  # row 7
        {"id": 10, "file_name": "~/x.jpg"},  # row 8: home dir
        {"id": 11, "file_name": "s3://bucket/x.jpg"},  # row 9: a URL
        {"id": 12.0, "file_name": "f.jpg"},  # row 10: float id, equals annotation image_id 12
    ],
    "annotations": [
        {"id": 100, "image_id": 1, "bbox": [1.5, 2.25, 3, 4.125], "category_id": 1},
        {"id": 101, "image_id": 7, "bbox": [0, 0, 1, 1]},
        {"id": 102, "image_id": "7"},
        {"id": 103, "image_id": 999},  # orphan
        {"id": 104},  # orphan: no image_id
        5,
        {"id": 105, "image_id": "abc", "segmentation": {"size": [3, 4], "counts": "a1b"}},
        {"id": 106, "image_id": 1, "bbox": [1e-7, 123456789.125, 0.1, 0.2]},
        {"id": 107, "image_id": 3},
        {"id": 108, "image_id": 12},
    ],
    "categories": [{"id": 1, "name": "a"}, {"name": "no id"}],
}


@pytest.mark.parametrize("shard_images", [1, 2, 3, 1000])
@pytest.mark.parametrize("order", ["images-first", "annotations-first"])
def test_hostile_names_duplicates_orphans(shard_images, order, tmp_path):
    keys = ["images", "annotations"] if order == "images-first" else ["annotations", "categories", "images"]
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps({k: HOSTILE[k] for k in keys} | HOSTILE))
    index = build_index(str(path), "/r", str(tmp_path / "idx"), dataset="ds", shard_images=shard_images, progress=False)
    # coco_rows counts 1 orphan: the image without an id puts None among its known ids, so the
    # annotation without an image_id is neither attached nor counted there. The index counts it.
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r", dataset="ds", orphans=2)

    rows = _by_id(index_rows(str(tmp_path / "idx")))
    assert sorted(rows) == sorted(
        ["ds/1", "ds/2", "ds/3", "ds/4", "ds/1#dup4", "ds/7", "ds/7#dup6", "ds/abc", "ds/10", "ds/11", "ds/12.0"]
    )
    assert rows["ds/1"]["uri"] == "/r/a.jpg" and rows["ds/abc"]["uri"] == "/r/sub/x.png"
    assert [a["id"] for a in rows["ds/1"]["annotations"]] == [100, 106]  # file order
    assert rows["ds/1#dup4"]["annotations"] == rows["ds/1"]["annotations"]  # a duplicate gets them too
    assert rows["ds/1#dup4"]["error"] == "source: image id 1 appears more than once in the COCO JSON"
    assert rows["ds/1#dup4"]["uri"] == ""
    assert [a["id"] for a in rows["ds/7"]["annotations"]] == [102]  # "7" is not 7 ...
    assert [a["id"] for a in rows["ds/7#dup6"]["annotations"]] == [101]  # ... but its image_id text is
    assert [a["id"] for a in rows["ds/12.0"]["annotations"]] == [108]
    assert rows["ds/1"]["annotations"][1]["bbox"] == [1e-7, 123456789.125, 0.1, 0.2]
    for iid, word in [("ds/2", "escapes"), ("ds/3", "escapes"), ("ds/10", "escapes"), ("ds/11", "escapes")]:
        assert word in rows[iid]["error"] and rows[iid]["uri"] == ""
    assert rows["ds/4"]["error"] == "source: image has no file_name"
    assert rows["ds/1"]["meta"] == {"width": 4, "height": 3, "file_name": "a.jpg"}
    c = index["counts"]
    assert (c["images"], c["annotations"], c["orphan_annotations"], c["duplicate_ids"]) == (11, 9, 2, 2)
    assert c["error_rows"] == 7 and c["categories"] == 1
    assert c["shards"] == -(-11 // shard_images)


def test_shards_sorted_listed_and_readable(tmp_path):
    path = tmp_path / "ids.json"
    ids = [9, 3, 7, 1, 8, 2, 6]
    path.write_text(
        json.dumps(
            {
                "images": [{"id": i, "file_name": f"{i}.jpg"} for i in ids],
                "annotations": [{"id": 10 * i, "image_id": i} for i in reversed(ids)],
            }
        )
    )
    index = build_index(str(path), "/r", str(tmp_path / "idx"), dataset="d", shard_images=3, progress=False)
    shards = list_shards(str(tmp_path / "idx"))
    assert [Path(s).name for s in shards] == ["shard-00000.parquet", "shard-00001.parquet", "shard-00002.parquet"]
    got = [pq.read_table(s).column("image_id").to_pylist() for s in shards]
    # Shard k = rows [3k, 3k+3) of the images list, each sorted numerically by id.
    assert got == [["d/3", "d/7", "d/9"], ["d/1", "d/2", "d/8"], ["d/6"]]
    assert [s["rows"] for s in index["shards"]] == [3, 3, 1]
    assert all(pq.read_schema(s).equals(ROW_SCHEMA) for s in shards)
    assert index["source"]["size"] == path.stat().st_size and len(index["source"]["sha256"]) == 64
    assert json.loads((tmp_path / "idx" / "categories.json").read_text()) == []
    assert read_index(str(tmp_path / "idx")) == index


def test_memory_root_matches_local(tmp_path):
    path = _real(REAL_JSONS[1])
    build_index(str(path), "/data/imgs", "memory://lift3d-index-test/idx", shard_images=3, progress=False)
    build_index(str(path), "/data/imgs", str(tmp_path / "local"), shard_images=3, progress=False)
    mem = index_rows("memory://lift3d-index-test/idx")
    assert mem.table.equals(index_rows(str(tmp_path / "local")).table)
    assert all(s.startswith("memory://") for s in list_shards("memory://lift3d-index-test/idx"))
    _assert_same_as_coco_rows(path, "memory://lift3d-index-test/idx")


def test_rebuild_removes_stale_shards(tmp_path):
    path = _real(REAL_JSONS[1])
    out = tmp_path / "idx"
    build_index(str(path), "/r", str(out), shard_images=1, progress=False)
    assert len(list(out.glob("shard-*.parquet"))) == 4
    build_index(str(path), "/r", str(out), shard_images=10, progress=False)
    assert sorted(p.name for p in out.glob("*")) == ["categories.json", "index.json", "shard-00000.parquet"]
    assert index_rows(str(out)).table.num_rows == 4


def test_fallback_one_parse_per_array(tmp_path, monkeypatch):
    """The multi-prefix trick works with the installed ijson; without it the result is the same."""
    assert coco_index._multi_prefix_works()
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps(HOSTILE))
    monkeypatch.setattr(coco_index, "_multi_prefix_works", lambda: False)
    build_index(str(path), "/r", str(tmp_path / "idx"), shard_images=2, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r", orphans=2)


@pytest.mark.parametrize(
    "text, message",
    [
        ('{"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [', "not valid JSON"),
        ('[{"images": []}]', "needs an `images` list"),
        ('{"annotations": [{"image_id": 1}]}', "needs an `images` list"),
        ('{"images": {"a": 1}}', "needs an `images` list"),
        ('{"images": [{"id": 1}], "annotations": [{"image_id": 1}], "images": [{"id": 2}]}', "more than one"),
    ],
)
def test_bad_json_is_a_source_error(text, message, tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(SourceError, match=message):
        build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    assert not (tmp_path / "idx" / "index.json").exists()


def test_missing_inputs_and_empty_images(tmp_path):
    with pytest.raises(SourceError, match="file not found"):
        build_index(str(tmp_path / "nope.json"), "/r", str(tmp_path / "idx"), progress=False)
    with pytest.raises(ValueError, match="shard_images"):
        build_index(str(tmp_path / "nope.json"), "/r", str(tmp_path / "idx"), shard_images=0, progress=False)
    with pytest.raises(SourceError, match="no index.json"):
        index_rows(str(tmp_path))
    path = tmp_path / "empty.json"
    path.write_text('{"images": [], "annotations": [{"image_id": 1}], "categories": [{"id": 3}]}')
    index = build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    assert (index["counts"]["images"], index["counts"]["shards"], index["counts"]["orphan_annotations"]) == (0, 0, 1)
    rows = index_rows(str(tmp_path / "idx"))
    assert rows.table.num_rows == 0 and rows.table.schema.equals(ROW_SCHEMA) and rows.categories == [{"id": 3}]


def _write_big_json(path: Path, n_images: int, per_image: int) -> None:
    """A synthetic Objects365-like JSON, streamed to disk (never held in memory)."""
    with path.open("w") as f:
        f.write('{"images": [')
        f.write(
            ", ".join(
                f'{{"height": 512, "id": {i}, "width": 769, "file_name": "patch0/objects365_v1_{i:08d}.jpg"}}'
                for i in range(1, n_images + 1)
            )
        )
        f.write('], "annotations": [')
        for i in range(1, n_images + 1):
            if i > 1:
                f.write(", ")
            f.write(
                ", ".join(
                    f'{{"id": {i * per_image + j}, "iscrowd": 0, "area": {i * 0.25 + j:.4f}, '
                    f'"bbox": [{j * 10.5}, {i % 500 + 0.125}, 40.25, 30.5], "image_id": {i}, "category_id": {j}}}'
                    for j in range(per_image)
                )
            )
        f.write('], "categories": [{"id": 1, "name": "person"}]}')


def test_peak_memory_is_bounded_by_a_shard_not_the_json(tmp_path):
    """20 k images / 200 k boxes: the build's RSS growth stays far below the JSON's size.

    Measured in a fresh interpreter (ru_maxrss is a high-water mark): imports and a warm-up build
    first, then the real build; json.load of this file alone takes several times its size.
    """
    big = tmp_path / "big.json"
    _write_big_json(big, 20_000, 10)
    size = big.stat().st_size
    script = textwrap.dedent(
        f"""
        import json, resource
        from pipeline.coco_index import build_index
        tiny = {str(tmp_path / "tiny.json")!r}
        open(tiny, "w").write('{{"images": [{{"id": 1, "file_name": "a"}}], "annotations": [{{"image_id": 1}}]}}')
        build_index(tiny, "/r", {str(tmp_path / "warm")!r}, progress=False)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        index = build_index({str(big)!r}, "/r", {str(tmp_path / "idx")!r}, shard_images=2000, progress=False)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        print(json.dumps({{"before": before, "after": after, "counts": index["counts"]}}))
        """
    )
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["counts"]["images"] == 20_000 and got["counts"]["annotations"] == 200_000
    assert got["counts"]["shards"] == 10
    growth = got["after"] - got["before"]
    assert growth < size / 3, f"RSS grew {growth / 1e6:.1f} MB for a {size / 1e6:.1f} MB JSON"
