"""`lift3d index` (pipeline.coco_index): the streamed Parquet index gives exactly coco_rows' rows."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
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


def _assert_same_as_coco_rows(json_path: Path, index_dir: str, images: str = "/data/imgs", dataset=None) -> None:
    """Same rows, categories and orphan count as coco_rows."""
    got = index_rows(index_dir)
    want = coco_rows(CocoSource(annotations=str(json_path), images=images, dataset=dataset))
    g, w = _by_id(got), _by_id(want)
    assert list(g) and sorted(g) == sorted(w)
    for image_id in w:
        assert g[image_id] == w[image_id], image_id
    assert got.categories == want.categories
    assert got.orphan_annotations == want.orphan_annotations  # type: ignore[attr-defined]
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
        {"id": 7, "file_name": "i7.jpg"},  # row 6: the same id as row 5 (its text) -> #dup6, another file
        {"id": "abc", "file_name": "sub/x.png"},  # row 7
        {"id": 10, "file_name": "~/x.jpg"},  # row 8: home dir
        {"id": 11, "file_name": "s3://bucket/x.jpg"},  # row 9: a URL
        {"id": 12.0, "file_name": "f.jpg"},  # row 10: float id, not annotation image_id 12's
        {"id": 1.0, "file_name": "one.jpg"},  # row 11: not id 1 (its text), nor given its boxes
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
        {"id": 108, "image_id": 12},  # orphan: 12 is not 12.0
        {"id": 109, "image_id": 12.0},
    ],
    "categories": [{"id": 1, "name": "a"}, {"name": "no id"}],
}


HOSTILE_ORDER = ["ds/1", "ds/1#dup4", "ds/2", "ds/3", "ds/4", "ds/7#dup6", "ds/10", "ds/11"]
HOSTILE_ORDER += ["ds/1.0", "ds/12.0", "ds/7", "ds/abc"]


@pytest.mark.parametrize("shard_images", [1, 2, 3, 1000])
@pytest.mark.parametrize("order", ["images-first", "annotations-first"])
@pytest.mark.parametrize("bucket_rows", [None, 1, 5])
def test_hostile_names_duplicates_orphans(shard_images, order, bucket_rows, tmp_path, monkeypatch):
    if bucket_rows:  # spill buckets of 1 or 5 rows: groups split across buckets get their copies
        monkeypatch.setattr(coco_index, "_ROW_GROUP", 1)
        monkeypatch.setattr(coco_index, "_MAX_OPEN_SPILLS", -(-12 // bucket_rows))
    keys = ["images", "annotations"] if order == "images-first" else ["annotations", "categories", "images"]
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps({k: HOSTILE[k] for k in keys} | HOSTILE))
    index = build_index(str(path), "/r", str(tmp_path / "idx"), dataset="ds", shard_images=shard_images, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r", dataset="ds")

    rows = _by_id(index_rows(str(tmp_path / "idx")))
    assert sorted(rows) == sorted(HOSTILE_ORDER)
    assert rows["ds/abc"]["uri"] == "/r/sub/x.png"
    assert [a["id"] for a in rows["ds/1"]["annotations"]] == [100, 106]  # file order
    assert rows["ds/1#dup4"]["annotations"] == rows["ds/1"]["annotations"]  # a duplicate gets them too
    assert rows["ds/1.0"]["annotations"] == [] and (rows["ds/1.0"]["uri"], rows["ds/1.0"]["error"]) == (
        "/r/one.jpg",
        "",
    )
    # 1 and its repeat name two files: whose annotations 100 and 106 are is unknown
    mixed = "appears more than once in the COCO JSON with different file_names"
    assert mixed in rows["ds/1"]["error"] and rows["ds/1"]["uri"] == ""
    assert rows["ds/1#dup4"]["error"].startswith("source: image id 1 ") and mixed in rows["ds/1#dup4"]["error"]
    assert rows["ds/1#dup4"]["uri"] == ""
    # "7" and 7 are one id (its text) of two files: both get the annotations of either spelling, and fail
    assert (
        [a["id"] for a in rows["ds/7"]["annotations"]]
        == [101, 102]
        == [a["id"] for a in rows["ds/7#dup6"]["annotations"]]
    )
    assert mixed in rows["ds/7"]["error"] and rows["ds/7#dup6"]["error"].startswith("source: image id 7 ")
    assert mixed in rows["ds/7#dup6"]["error"] and rows["ds/7"]["uri"] == rows["ds/7#dup6"]["uri"] == ""
    assert [a["id"] for a in rows["ds/12.0"]["annotations"]] == [109]
    assert rows["ds/1"]["annotations"][1]["bbox"] == [1e-7, 123456789.125, 0.1, 0.2]
    for iid, word in [("ds/2", "escapes"), ("ds/3", "escapes"), ("ds/10", "escapes"), ("ds/11", "escapes")]:
        assert word in rows[iid]["error"] and rows[iid]["uri"] == ""
    assert rows["ds/4"]["error"] == "source: image has no file_name"
    assert rows["ds/1"]["meta"] == {"width": 4, "height": 3, "file_name": "a.jpg", "coco_wh": [4, 3]}
    c = index["counts"]
    assert (c["images"], c["annotations"], c["orphan_annotations"], c["duplicate_ids"]) == (12, 10, 3, 2)
    assert c["error_rows"] == 9 and c["categories"] == 1
    assert c["shards"] == -(-12 // shard_images)
    # Output order: integer ids numerically (a duplicate after its original), then the others by text.
    assert [r["image_id"] for r in index_rows(str(tmp_path / "idx")).table.to_pylist()] == HOSTILE_ORDER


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
    assert [Path(s).name for s in shards] == [
        "shard-00000.parquet",
        "shard-00001.parquet",
        "shard-00002.parquet",
    ]
    got = [pq.read_table(s).column("image_id").to_pylist() for s in shards]
    # Shard k = images ranked [3k, 3k+3) by id: globally sorted, whatever the JSON's order.
    assert got == [["d/1", "d/2", "d/3"], ["d/6", "d/7", "d/8"], ["d/9"]]
    assert [(s["rows"], s["first_id"], s["last_id"]) for s in index["shards"]] == [
        (3, "d/1", "d/3"),
        (3, "d/6", "d/8"),
        (1, "d/9", "d/9"),
    ]
    assert [s["annotations"] for s in index["shards"]] == [3, 3, 1]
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


def test_an_index_of_another_json_or_a_folder_of_files_is_not_replaced(tmp_path):
    """QA: `lift3d index other.json --out idx` over another JSON's index replaced it without a word (the
    runs of idx then lifted the other dataset into their roots under the same config hash), and an --out
    holding a user's files got the shards among them. Both are refused, nothing written; the same JSON's
    index is rebuilt, and a rebuild killed before its index.json (shards left) is taken up again, by any
    JSON (without index.json nothing says whose the shards were)."""
    a, b = _real(REAL_JSONS[1]), _real(REAL_JSONS[0])
    out = tmp_path / "idx"
    build_index(str(a), "/r", str(out), progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError, match=f"--out {out} holds the index of another JSON \\({a}\\)"):
        build_index(str(b), "/r", str(out), progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    build_index(os.path.relpath(a), "/r", str(out), progress=False)  # the same file, spelled otherwise
    # the same JSON with its images elsewhere: runs of idx would read other files under the same ids (QA)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError, match=f"--out {out} holds this JSON's index with its images under /r, not /s"):
        build_index(str(a), "/s", str(out), progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    build_index(str(a), "/r/", str(out), progress=False)  # the same folder, spelled otherwise
    assert coco_index._same_folder("s3://b/train/", "S3://b//train") and not coco_index._same_folder(
        "s3://b/t", "s3://b/u"
    )
    (out / "index.json").unlink()  # as a rebuild killed before its last write
    build_index(str(b), "/r", str(out), progress=False)
    assert index_rows(str(out)).table.num_rows == index_rows_count(b)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match=f"--out {mine} holds files of its own \\(notes.txt\\)"):
        build_index(str(a), "/r", str(mine), progress=False)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


def index_rows_count(path) -> int:
    """How many images coco_rows reads from the COCO JSON at path (the index must hold as many)."""
    from pipeline.config import CocoSource
    from pipeline.sources import coco_rows

    return coco_rows(CocoSource(annotations=str(path), images="/r")).table.num_rows


def test_fallback_one_parse_per_array(tmp_path, monkeypatch):
    """The multi-prefix trick works with the installed ijson; without it the result is the same."""
    assert coco_index._multi_prefix_works()
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps(HOSTILE))
    monkeypatch.setattr(coco_index, "_multi_prefix_works", lambda: False)
    build_index(str(path), "/r", str(tmp_path / "idx"), shard_images=2, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r")


@pytest.mark.parametrize("order", [["images", "annotations"], ["annotations", "categories", "images"]])
def test_items_spanning_reads_keep_their_tags(order, tmp_path, monkeypatch):
    """7-byte reads: items straddle read boundaries and several finish per read; tags stay aligned."""
    monkeypatch.setattr(coco_index, "_READ_SIZE", 7)
    path = tmp_path / "hostile.json"
    path.write_text(json.dumps({k: HOSTILE[k] for k in order} | HOSTILE))
    build_index(str(path), "/r", str(tmp_path / "idx"), shard_images=3, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r")


@pytest.mark.parametrize(
    "text, message",
    [
        (
            '{"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [',
            r"not valid JSON \(parse error: premature EOF",
        ),
        ("", "the file is empty"),  # yajl said "premature EOF" (QA)
        ("\ufeff \n\t" + " " * 70_000, "the file is empty"),
        (" " * 70_000 + "{", "not valid JSON"),
        # yajl's limit, not the file's: json.load (the coco source) reads it; said so, not "not valid JSON"
        ('{"images": [{"id": 1000000000000000000000000000000, "file_name": "a.jpg"}]}', "lies beyond 64 bits"),
        ('[{"images": []}]', "needs an `images` list"),
        ('{"annotations": [{"image_id": 1}]}', "needs an `images` list"),
        ('{"images": {"a": 1}}', "needs an `images` list"),
        ('{"images": [{"id": 1}], "annotations": [{"image_id": 1}], "images": [{"id": 2}]}', "more than one"),
        # Two in a row: their items read as one array (QA); the second empty, or not an array, all the same.
        ('{"images": [{"id": 1}], "images": [{"id": 2}], "annotations": []}', "more than one top-level `images`"),
        ('{"images": [{"id": 1}], "images": []}', "more than one top-level `images`"),
        ('{"images": [{"id": 1}], "categories": [], "categories": 5}', "more than one top-level `categories`"),
        (
            '{"annotations": [{"image_id": 1}], "images": [{"id": 1}], "annotations": [3]}',
            "`annotations` key",
        ),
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
    assert (index["counts"]["images"], index["counts"]["shards"], index["counts"]["orphan_annotations"]) == (
        0,
        0,
        1,
    )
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
            f.write(", " if i > 1 else "")
            f.write(
                ", ".join(
                    f'{{"id": {i * per_image + j}, "iscrowd": 0, "area": {i * 0.25 + j:.4f}, "bbox": '
                    f'[{j * 10.5}, {i % 500 + 0.125}, 40.25, 30.5], "image_id": {i}, "category_id": {j}}}'
                    for j in range(per_image)
                )
            )
        f.write('], "categories": [{"id": 1, "name": "person"}]}')


_MEMORY_PROBE = """
import json, sys
from pipeline.config import CocoSource
from pipeline.coco_index import build_index
from pipeline.sources import coco_rows

mode, big, tiny, tmp = sys.argv[1:5]
def peak():
    # VmHWM, this process's own high-water mark: ru_maxrss would include the RSS of the process
    # that spawned us (Linux carries the parent's high-water mark across fork + exec)
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:"))

with open(tiny, "w") as f:
    f.write(json.dumps({"images": [{"id": 1, "file_name": "a"}], "annotations": [{"image_id": 1}]}))
# warm up only the code this mode measures: imports and first-use allocations
if mode == "index":
    build_index(tiny, "/r", tmp + "/warm", progress=False)
else:
    coco_rows(CocoSource(annotations=tiny, images="/r"))
before = peak()
if mode == "index":
    out = build_index(big, "/r", tmp + "/idx", shard_images=2000, progress=False)["counts"]
else:
    out = {"images": coco_rows(CocoSource(annotations=big, images="/r")).table.num_rows}
print(json.dumps({"grew": peak() - before, "counts": out}))
"""


def test_peak_memory_is_bounded_by_a_shard_not_the_json(tmp_path):
    """20 k images / 200 k boxes (~26 MB of JSON), 10 shards: the build's RSS growth is a small
    fraction of what coco_rows (json.load) needs for the same file, each measured in a fresh
    interpreter after the same warm-up.

    At this size the allocators' fixed overhead (~50 MB) dominates the build's growth; the
    million-image numbers are in scripts/bench_index.py.
    """
    big = tmp_path / "big.json"
    _write_big_json(big, 20_000, 10)
    size = big.stat().st_size
    root = Path(__file__).resolve().parents[2]

    def probe(mode: str) -> dict:
        # each measurement in its own fresh interpreter: ru_maxrss is a process's high-water mark
        proc = subprocess.run(
            [sys.executable, "-c", _MEMORY_PROBE, mode, str(big), str(tmp_path / "tiny.json"), str(tmp_path)],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout.strip().splitlines()[-1])

    idx, coco = probe("index"), probe("coco")
    assert coco["counts"]["images"] == idx["counts"]["images"] == 20_000
    assert idx["counts"]["annotations"] == 200_000 and idx["counts"]["shards"] == 10
    index_mb, coco_mb = idx["grew"] / 1e6, coco["grew"] / 1e6
    assert coco_mb > 4 * size / 1e6  # json.load's Python objects: many times the file
    assert index_mb < coco_mb / 2.5, f"index build grew {index_mb:.0f} MB, coco_rows {coco_mb:.0f} MB"
    assert index_mb < 150, f"index build grew {index_mb:.0f} MB for a {size / 1e6:.0f} MB JSON"


def test_non_integer_category_id_is_a_source_error(tmp_path):
    path = tmp_path / "c.json"
    images = [{"id": 1, "file_name": "a.jpg"}]
    path.write_text(json.dumps({"images": images, "categories": [{"id": 1}, {"id": "misc"}]}))
    with pytest.raises(SourceError, match=r"categories\[1\] .*'misc'.*must be integers"):
        build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    assert not (tmp_path / "idx" / "categories.json").exists()
    # An index built before this check: reading it names its categories.json.
    path.write_text(json.dumps({"images": images, "categories": [{"id": 1}]}))
    build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    (tmp_path / "idx" / "categories.json").write_text(json.dumps([{"id": "misc"}]))
    with pytest.raises(SourceError, match=r"idx/categories.json: categories\[0\]"):
        index_rows(str(tmp_path / "idx"))


ODD_IDS = {
    # a repeated id's #dup<row> would be a real id: both readers take the next free number
    "dup-before-real": ([1, "1#dup2", 1], ["ds/1", "ds/1#dup2", "ds/1#dup3"]),
    "dup-after-real": ([1, 1, "1#dup1"], ["ds/1", "ds/1#dup2", "ds/1#dup1"]),
    "dups-chain": ([1, 1, "1#dup1", "1#dup2", 1, "1", "1#dup5"], None),
    "str-dups": (["a", "a", "a#dup1", "a#dup2", 7, "7#dup4", 7], None),
    "no-collision": ([3, 1, 3, "x", "x", 3], ["ds/3", "ds/1", "ds/3#dup2", "ds/x", "ds/x#dup4", "ds/3#dup5"]),
    # "-0" is not the text of 0: not a duplicate
    "minus-zero": ([0, "-0", "0"], ["ds/0", "ds/-0", "ds/0#dup2"]),
    # a list or an object as id is its text too: annotations find it by that
    "unhashable": (
        [[1], 2, {"k": 1}, [1], "[1]#dup3"],
        ["ds/[1]", "ds/2", "ds/{'k': 1}", "ds/[1]#dup4", "ds/[1]#dup3"],
    ),
}


@pytest.mark.parametrize("case", sorted(ODD_IDS))
@pytest.mark.parametrize("shard_images", [1, 2, 1000])
@pytest.mark.parametrize("order", ["images-first", "annotations-first"])
@pytest.mark.parametrize("files", ["one per id", "one per row"])
def test_duplicate_and_odd_ids_match_coco_rows(case, shard_images, order, files, tmp_path, monkeypatch):
    monkeypatch.setattr(coco_index, "_ROW_GROUP", 1)  # buckets of 1-2 rows: copies across buckets too
    monkeypatch.setattr(coco_index, "_MAX_OPEN_SPILLS", 4)
    ids, want = ODD_IDS[case]
    images = [{"id": i, "file_name": f"{i if files == 'one per id' else n}.jpg"} for n, i in enumerate(ids)]
    anns = [{"id": 100 + n, "image_id": i} for n, i in enumerate(ids + [[1], {"k": 1}, 999])]
    doc = {"images": images, "annotations": anns, "categories": None}
    if order == "annotations-first":
        doc = {"annotations": anns, "categories": None, "images": images}
    path = tmp_path / "ds.json"
    path.write_text(json.dumps(doc))
    build_index(str(path), "/r", str(tmp_path / "idx"), dataset="ds", shard_images=shard_images, progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r", dataset="ds")
    got = index_rows(str(tmp_path / "idx")).table.to_pylist()
    assert len({r["image_id"] for r in got}) == len(ids)
    if want is not None:
        assert sorted(r["image_id"] for r in got) == sorted(want)
    texts = [f"{i}" for i in ids]
    firsts = {f"ds/{t}" for n, t in enumerate(texts) if t not in texts[:n]}
    assert {r["image_id"] for r in got} >= firsts  # every first occurrence keeps its id
    if files == "one per row":  # a first occurrence whose id (its text) a later row repeats fails too
        firsts -= {f"ds/{t}" for t in texts if texts.count(t) > 1}
    assert {r["image_id"] for r in got if r["error"] == ""} == firsts


@pytest.mark.parametrize("value", ["null", "5", '"abc"', '{"a": {"id": 1}}'])
def test_non_list_annotations_or_categories_match_coco_rows(value, tmp_path):
    path = tmp_path / "ds.json"
    path.write_text(f'{{"images": [{{"id": 1, "file_name": "a.jpg"}}], "annotations": {value}, "categories": {value}}}')
    build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r")


def test_too_deeply_nested_json_is_a_source_error_in_both_readers(tmp_path):
    path = tmp_path / "deep.json"
    deep = json.dumps({"image_id": 1, "x": 0}).replace("0", "[" * 5000 + "]" * 5000)
    path.write_text(f'{{"images": [{{"id": 1, "file_name": "a.jpg"}}], "annotations": [{deep}]}}')
    with pytest.raises(SourceError, match="nests too deeply"):
        build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    with pytest.raises(SourceError, match="nests too deeply"):
        coco_rows(CocoSource(annotations=str(path), images="/r"))


@pytest.mark.parametrize("fallback", [False, True])
def test_a_byte_order_mark_is_read_as_coco_rows_reads_it(fallback, tmp_path, monkeypatch):
    """A JSON saved by a Windows tool starts with a UTF-8 BOM; json.load steps over it, so must the index."""
    path = _real(REAL_JSONS[2])
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    if fallback:
        monkeypatch.setattr(coco_index, "_multi_prefix_works", lambda: False)
    index = build_index(str(bom), "/data/imgs", str(tmp_path / "idx"), dataset="d", progress=False)
    assert index["counts"]["annotations"] == len(json.loads(path.read_text())["annotations"]) > 0
    _assert_same_as_coco_rows(bom, str(tmp_path / "idx"), dataset="d")
    empty = tmp_path / "empty.json"
    empty.write_bytes(b'\xef\xbb\xbf{"images": []}')  # the no-images check parses it too
    assert build_index(str(empty), "/r", str(tmp_path / "idx2"), progress=False)["counts"]["images"] == 0


def test_nan_says_why_the_stream_refuses_it(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text('{"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [{"image_id": 1, "area": NaN}]}')
    assert coco_rows(CocoSource(annotations=str(path), images="/r")).table.num_rows == 1  # json.load takes it
    with pytest.raises(SourceError, match="not valid JSON.*NaN and Infinity are not JSON.*write them as null"):
        build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)


def test_a_file_name_with_a_lone_surrogate(tmp_path, monkeypatch):
    """json.dumps writes a file name that is not UTF-8 as "\\udcff". ijson's C backend cannot read it: a
    refusal that says so (it was a bare codec message); its Python backend can: the rows of coco_rows
    (id %XX, the file read by its own bytes)."""
    import ijson

    path = tmp_path / "c.json"
    images = [
        {"id": 1, "file_name": "a.jpg"},
        {"id": 2, "file_name": "b-\udcff.jpg"},
        {"id": "x\udcff", "file_name": "a.jpg"},
    ]
    path.write_text(json.dumps({"images": images, "annotations": [], "categories": []}))
    if ijson.backend == "yajl2_c":
        with pytest.raises(
            SourceError, match=r"c.json cannot be streamed: .*lone surrogate .*`source: \{type: coco\}`"
        ):
            build_index(str(path), "/r", str(tmp_path / "c_idx"), dataset="ds", progress=False)
    python = ijson.get_backend("python")  # an ijson whose every reader is the Python one
    monkeypatch.setattr("ijson.items", python.items)
    monkeypatch.setattr("ijson.parse", python.parse)
    build_index(str(path), "/r", str(tmp_path / "idx"), dataset="ds", progress=False)
    _assert_same_as_coco_rows(path, str(tmp_path / "idx"), images="/r", dataset="ds")
    rows = _by_id(index_rows(str(tmp_path / "idx")))
    assert sorted(rows) == ["ds/1", "ds/2", "ds/x%FF"]
    assert rows["ds/2"]["uri"] == "/r/b-%FF.jpg" and rows["ds/2"]["meta"]["exact_uri"] == "/r/b-\udcff.jpg"


def test_an_index_never_goes_into_a_run_root_nor_a_run_into_an_index(tmp_path):
    """`lift3d index --out ROOT` of a run's root replaced its categories.json with COCO's (the run's
    segment table; the next run refused the root, export labelled by the wrong table), and a run
    into an index folder left run.json there and failed on 'categories.json holds no categories
    list' (QA). Both are refused, naming the other kind of folder, and nothing is written."""
    from pipeline import runner
    from pipeline.config import ConfigError, RunConfig

    path = _real(REAL_JSONS[1])
    root = tmp_path / "run"
    root.mkdir()
    (root / "run.json").write_text('{"config_hash": "h"}')
    (root / "categories.json").write_text('{"categories": [{"segment": 0, "id": 1, "name": "bed"}]}')
    with pytest.raises(ValueError, match="is the output root of a lift3d run"):
        build_index(str(path), "/r", str(root), progress=False)
    assert sorted(p.name for p in root.iterdir()) == ["categories.json", "run.json"]
    assert "bed" in (root / "categories.json").read_text()

    idx = tmp_path / "idx"
    build_index(str(path), "/r", str(idx), progress=False)
    before = sorted(p.name for p in idx.iterdir())
    frames = tmp_path / "frames.jsonl"
    frames.write_text('{"image": "a.png", "depth": "d.png", "depth_scale": 1000}\n')
    cfg = RunConfig.model_validate(
        {
            "source": {"type": "manifest", "path": str(frames)},
            "stages": {
                "intrinsics": {"backend": "default_fov"},
                "metric_depth": {"backend": "input", "column": "depth"},
            },
            "output": str(idx),
        }
    )
    with pytest.raises(ConfigError, match="holds a `lift3d index`"):
        runner.plan_input(cfg, retry_failed=False, force_config=False)
    assert sorted(p.name for p in idx.iterdir()) == before


def test_progress_sizes_read_sensibly_for_small_and_large_files():
    """A small JSON's progress read 'read 0 of 0 MB' (QA)."""
    from pipeline.coco_index import _megabytes

    assert _megabytes(20_000, 48_000) == "20 of 48 kB"
    assert _megabytes(1_250_000, 3_500_000) == "1.2 of 3.5 MB"
    assert _megabytes(1_500_000_000, 25_000_000_000) == "1,500 of 25,000 MB"


def _plain_depths(text: str) -> tuple[int, int]:
    """(deepest, final) nesting of a JSON text, walked a character at a time (the reference)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest, depth


def test_the_depth_guard_counts_brackets_outside_strings_across_any_chunking():
    """Brackets in file names, escaped quotes and runs of backslashes, cut into chunks of 1-9 bytes
    (an escape split between two reads): the same depths as a walk of the text."""
    from pipeline.coco_index import _DepthGuard

    rng = np.random.default_rng(0)
    pieces = ["[", "]", "{", "}", '"', "\\", "a", ",", "\\\\", '\\"', "é"]
    for _ in range(1500):
        names = ["".join(rng.choice(pieces, int(rng.integers(0, 12)))) for _ in range(int(rng.integers(1, 4)))]
        text = json.dumps({"images": [{"file_name": n, "segmentation": [[1, [2]], {"k": "]}\\"}]} for n in names]})
        data = text.encode()
        guard, i = _DepthGuard(), 0
        while i < len(data):
            k = int(rng.integers(1, 10))
            guard.feed(data[i : i + k])
            i += k
        assert (guard.deepest, guard.depth, guard.in_string) == (*_plain_depths(text), False), text


def test_a_json_nested_too_deeply_is_refused_before_it_is_parsed(tmp_path):
    """ijson keeps a prefix string a level: 40 000 nested lists in an 80 KB file took 4 GB, 100 000 got
    the process killed for memory without a word (QA). Beyond MAX_DEPTH levels the file is refused."""
    from pipeline.coco_index import MAX_DEPTH, count_images

    n = 100_000
    path = tmp_path / "deep.json"
    path.write_text('{"images": [{"id": 1, "file_name": "1.jpg", "x": ' + "[" * n + "]" * n + "}]}")
    message = rf"the JSON nests too deeply to read \(deeper than {MAX_DEPTH} arrays or objects"
    with pytest.raises(SourceError, match=message):
        build_index(str(path), "/r", str(tmp_path / "idx"), progress=False)
    with pytest.raises(SourceError, match=message):
        count_images(str(path))
    ok = tmp_path / "ok.json"  # as deep as allowed: read
    ok.write_text(
        '{"images": [{"id": 1, "file_name": "1.jpg", "x": ' + "[" * (MAX_DEPTH - 3) + "]" * (MAX_DEPTH - 3) + "}]}"
    )
    assert count_images(str(ok)) == 1


def test_annotations_or_categories_of_another_type_are_noted_as_the_coco_source_notes_them(tmp_path):
    """`"annotations": {...}` gave an index of 0 annotations and no word, as the coco source did (QA); both
    now say the field is no list. A null field or an empty list is none, without a note."""
    images = [{"id": 1, "file_name": "a.jpg"}]
    for anns, cats, said in [
        ({"oops": 1}, [{"id": 1, "name": "x"}], ["`annotations` is an object"]),
        ("oops", "x", ["`annotations` is a string", "`categories` is a string"]),
        (None, [], []),
        ([], 3, ["`categories` is a number"]),
        (True, [{"id": 1}], ["`annotations` is a boolean"]),  # worded alike by both (review)
    ]:
        f = tmp_path / "c.json"
        f.write_text(json.dumps({"images": images, "annotations": anns, "categories": cats}))
        out = tmp_path / f"idx-{len(list(tmp_path.iterdir()))}"
        index = build_index(str(f), "/r", str(out), progress=False)
        notes = coco_index.index_notes(index, "here")
        want = coco_rows(CocoSource(annotations=str(f), images="/r")).notes
        assert [n.replace(f"source.annotations ({f})", "here") for n in want] == notes, (notes, want)
        assert len(notes) == len(said) and all(s in n for s, n in zip(said, notes, strict=True)), notes


def test_the_json_is_read_again_only_for_a_key_that_gave_no_items(tmp_path, monkeypatch):
    """The second parse that tells an empty list from another type ran whenever `categories` was absent
    (a COCO captions file): a multi-GB JSON streamed twice (review). It runs for a key that is there and
    gave no item."""
    calls = []
    real = coco_index._top_level_kinds
    monkeypatch.setattr(coco_index, "_top_level_kinds", lambda *a: calls.append(a) or real(*a))
    images = [{"id": 1, "file_name": "a.jpg"}]
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"images": images, "annotations": [{"id": 1, "image_id": 1, "caption": "a cat"}]}))
    build_index(str(f), "/r", str(tmp_path / "a"), progress=False)
    assert calls == []  # no categories key: nothing to tell
    f.write_text(json.dumps({"images": images, "annotations": [], "categories": [{"id": 1}]}))
    build_index(str(f), "/r", str(tmp_path / "b"), progress=False)
    assert len(calls) == 1  # an annotations key without items: a list, or not?
    f.write_text(json.dumps({"annotations": []}))
    with pytest.raises(SourceError, match="a COCO JSON needs an `images` list"):
        build_index(str(f), "/r", str(tmp_path / "c"), progress=False)
