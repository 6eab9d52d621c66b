"""Sources: folder (local and memory://), manifest paths, COCO rows."""

import csv
import json
import re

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
    fs.rm("/bucket/imgs/q.jpg")  # gone since it was listed: the reason names the URL, scheme and all
    out = fetch_batch({k: [r[k] for r in rows] for k in rows[0]})
    assert out["error"][0] == "fetch: missing file memory://bucket/imgs/q.jpg"  # was /bucket/imgs/q.jpg
    with pytest.raises(SourceError, match="not a folder"):
        folder_rows(FolderSource(path=str(tmp_path / "nope")))


def test_an_extension_without_a_dot_is_an_extension_and_one_with_a_dot_a_name_ending(tmp_path):
    """`extensions: [jpg]` matched `photo.xjpg` too (a bare suffix); it now means `.jpg`, while an
    ending with a dot of its own (`_rgb.png`) still picks one kind of file, as written."""
    for name in ("a.jpg", "b.XJPG", "c.JPG", "d_rgb.png", "d_depth.png", "ejpg"):
        (tmp_path / name).write_bytes(b"img")

    def ids(exts):
        rows = folder_rows(FolderSource(path=str(tmp_path), dataset="ds", extensions=exts)).table.to_pylist()
        return [r["image_id"] for r in rows]

    assert ids(["jpg"]) == ["ds/a.jpg", "ds/c.JPG"]
    assert ids(["jpg"]) == ids([".jpg"])
    assert ids(["_rgb.png"]) == ["ds/d_rgb.png"]
    assert FolderSource(path=str(tmp_path), extensions=["jpg"]).extensions == ["jpg"]  # kept as written: same hash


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


def test_manifest_bad_annotations_cell_fails_only_its_row(tmp_path):
    rows = [
        {"image": "a.png", "annotations": [{"id": 1, "category_id": 1, "bbox": [0, 0, 1, 1]}]},
        {"image": "b.png", "annotations": "not json"},
        {"image": "c.png", "annotations": '{"id": 1}'},
        {"image": "d.png", "annotations": ""},
        {"image": "e.png"},
    ]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [r["error"] for r in t[:1] + t[3:]] == ["", "", ""]
    assert len(json.loads(t[0]["annotations"])) == 1
    assert [json.loads(r["annotations"]) for r in t[3:]] == [[], []]
    assert "`annotations` is not valid JSON" in t[1]["error"] and "'not json'" in t[1]["error"]
    assert "`annotations` must be a JSON list" in t[2]["error"] and "dict" in t[2]["error"]


def test_manifest_bad_K_or_g_cam_cell_fails_only_its_row(tmp_path):
    (tmp_path / "m.csv").write_text(
        'image,K,g_cam\na.png,"[500,500,48,36]","[0,1,0]"\nb.png,"[500,500,48","[0,1,0]"\nc.png,"[500,500,48,36]",up\n'
    )
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.csv"))).table.to_pylist()
    assert t[0]["error"] == "" and json.loads(t[0]["meta"])["K"] == [500, 500, 48, 36]
    assert t[1]["error"].startswith("source: column `K` is not valid JSON") and "[500,500,48" in t[1]["error"]
    assert t[2]["error"].startswith("source: column `g_cam` is not valid JSON") and "'up'" in t[2]["error"]


def test_manifest_with_a_byte_order_mark(tmp_path):
    """Excel's "CSV UTF-8" starts with a BOM: the first header was read as '\ufeffimage' (the run
    refused: no row has an `image`) or '\ufeffimage_id' (the ids silently fell back to paths)."""
    (tmp_path / "m.csv").write_bytes(b"\xef\xbb\xbfimage_id,image\nframe_0,a.png\n")
    (tmp_path / "m.jsonl").write_bytes(b'\xef\xbb\xbf{"image": "a.png"}\n')
    (tmp_path / "bad.csv").write_bytes(b"image\n\xff\xfe.png\n")
    (row,) = manifest_rows(ManifestSource(path=str(tmp_path / "m.csv"))).table.to_pylist()
    assert row["image_id"] == "frame_0" and row["uri"].endswith("/a.png")
    (row,) = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert row["image_id"] == "m/a.png"
    with pytest.raises(SourceError, match="is not UTF-8 text"):
        manifest_rows(ManifestSource(path=str(tmp_path / "bad.csv")))


def test_parquet_manifest_extra_columns_of_any_type(tmp_path):
    """Timestamps, decimals and binary cells in extra columns (a `captured_at`, say) crashed the
    start with a JSON TypeError: dates become ISO text, decimals numbers, binary is not carried."""
    import datetime
    import decimal

    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pa.table(
        {
            "image": ["a.png"],
            "captured_at": [datetime.datetime(2024, 5, 1, 12, 30)],
            "day": [datetime.date(2024, 5, 1)],
            "price": pa.array([decimal.Decimal("1.25")], pa.decimal128(5, 2)),
            "thumb": [b"\x89PNG..."],
            "tags": [["a", "b"]],
        }
    )
    pq.write_table(t, tmp_path / "m.parquet")
    (row,) = manifest_rows(ManifestSource(path=str(tmp_path / "m.parquet"))).table.to_pylist()
    assert row["error"] == ""
    assert json.loads(row["meta"]) == {
        "captured_at": "2024-05-01T12:30:00",
        "day": "2024-05-01",
        "price": 1.25,
        "thumb": None,
        "tags": ["a", "b"],
    }


def test_manifest_boxes_3d_and_K_alt_text_cells_are_json(tmp_path):
    # A CSV ground-truth manifest (`lift3d eval --gt x.csv`) spells every list as text.
    box = {"annotation": 0, "corners_cam": [[0.0, 0.0, 1.0]] * 8}
    K, K_alt = "[500,500,48,36]", "[510,510,48,36]"
    with open(tmp_path / "m.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "K", "K_alt", "boxes_3d"])
        w.writerow(["a.png", K, K_alt, json.dumps([box])])
        w.writerow(["b.png", K, K_alt, '[{"annotation": 0'])
        w.writerow(["c.png", K, "[510,", ""])
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.csv"))).table.to_pylist()
    meta = json.loads(t[0]["meta"])
    assert t[0]["error"] == "" and meta["boxes_3d"] == [box] and meta["K_alt"] == [510, 510, 48, 36]
    assert t[1]["error"].startswith("source: column `boxes_3d` is not valid JSON"), t[1]["error"]
    assert t[2]["error"].startswith("source: column `K_alt` is not valid JSON") and "'[510,'" in t[2]["error"]


@pytest.mark.parametrize("bad_id", ["misc", None, 1.5, True, [1]])
def test_non_integer_category_id_is_a_source_error_naming_the_entry(bad_id, tmp_path):
    cats = [{"id": 1, "name": "chair"}, {"id": bad_id, "name": "misc"}]
    coco = {"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [], "categories": cats}
    (tmp_path / "c.json").write_text(json.dumps(coco))
    with pytest.raises(SourceError, match=r"source.annotations .*categories\[1\] .*must be integers"):
        coco_rows(CocoSource(annotations=str(tmp_path / "c.json"), images=str(tmp_path)))
    (tmp_path / "m.jsonl").write_text(json.dumps({"image": "a.png"}))
    (tmp_path / "cats.json").write_text(json.dumps({"categories": cats}))
    with pytest.raises(SourceError, match=r"source.categories .*cats.json.*categories\[1\] .*misc"):
        manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"), categories=str(tmp_path / "cats.json")))


@pytest.mark.parametrize(
    "doc, said",
    [
        ({"cats": [{"id": 1}]}, r"no `categories` list in it \(its keys: cats\)"),
        ({"categories": []}, r"no categories \(the list is empty\)"),
        ([], r"no categories \(the list is empty\)"),
        ([{"name": "x"}, "y"], r"no categories \(none of its 2 entries is an object with an `id`\)"),
        ({"categories": {"1": "chair"}}, "`categories` must be a list, got dict"),
    ],
)
def test_a_category_file_that_holds_no_table_says_so(doc, said, tmp_path):
    """Read as no table, it passed `validate`, and `run` then asked to "set `source.categories`", which
    was set (QA)."""
    (tmp_path / "m.jsonl").write_text(json.dumps({"image": "a.png"}))
    (tmp_path / "cats.json").write_text(json.dumps(doc))
    with pytest.raises(SourceError, match=rf"source.categories \({tmp_path}/cats.json\): {said}"):
        manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"), categories=str(tmp_path / "cats.json")))


def test_integer_like_category_ids_are_kept(tmp_path):
    cats = [{"id": 1}, {"id": 2.0}, {"id": "3"}, {"name": "no id"}, "junk"]
    (tmp_path / "m.jsonl").write_text(json.dumps({"image": "a.png"}))
    (tmp_path / "cats.json").write_text(json.dumps(cats))
    src = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"), categories=str(tmp_path / "cats.json")))
    assert src.categories == [{"id": 1}, {"id": 2.0}, {"id": "3"}]


def test_a_repeated_category_id_is_a_source_error(tmp_path):
    # Two names for one id: the points of that id could carry either; refuse rather than pick.
    cats = [{"id": 1, "name": "chair"}, {"id": 2, "name": "table"}, {"id": "1", "name": "seat"}]
    (tmp_path / "m.jsonl").write_text(json.dumps({"image": "a.png"}))
    (tmp_path / "cats.json").write_text(json.dumps(cats))
    with pytest.raises(SourceError, match=r"categories\[2\] repeats the id 1 of categories\[0\]"):
        manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"), categories=str(tmp_path / "cats.json")))


def _fetch(table, storage_options=None):
    rows = table.to_pylist()
    return fetch_batch({k: [r[k] for r in rows] for k in table.column_names}, storage_options)


def test_file_names_with_double_colons_are_read_literally(tmp_path):
    # fsspec.open would take `a::b.png` for the URL chain `a` :: `b.png`
    (tmp_path / "sub::dir").mkdir()
    for name in ("a::b.png", "sub::dir/c.png", "plain.png"):
        (tmp_path / name).write_bytes(name.encode())
    t = folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table
    out = _fetch(t)
    assert list(out["image_id"]) == ["ds/a::b.png", "ds/plain.png", "ds/sub::dir/c.png"]
    assert list(out["error"]) == ["", "", ""]
    assert list(out["image_bytes"]) == [b"a::b.png", b"plain.png", b"sub::dir/c.png"]
    inner = _fetch(folder_rows(FolderSource(path=str(tmp_path / "sub::dir"))).table)  # a `::` in the root
    assert list(inner["image_bytes"]) == [b"sub::dir/c.png"] and list(inner["error"]) == [""]


def test_file_names_with_double_colons_on_s3(s3_endpoint):
    import s3fs

    from tests.conftest import s3_options

    opts = s3_options(s3_endpoint)
    fs = s3fs.S3FileSystem(**opts)
    fs.mkdir("lift3d-colons")
    fs.pipe("lift3d-colons/imgs/a::b.png", b"1")
    fs.pipe("lift3d-colons/imgs/plain.png", b"2")
    out = _fetch(folder_rows(FolderSource(path="s3://lift3d-colons/imgs"), opts).table, opts)
    assert list(out["uri"]) == ["s3://lift3d-colons/imgs/a::b.png", "s3://lift3d-colons/imgs/plain.png"]
    assert list(out["image_bytes"]) == [b"1", b"2"] and list(out["error"]) == ["", ""]


def test_unexpected_fetch_exception_fails_only_its_row(tmp_path):
    (tmp_path / "ok.png").write_bytes(b"ok")
    batch = {
        "image_id": ["ds/odd", "ds/ok"],
        "uri": ["nosuchprotocol://bucket/x.png", str(tmp_path / "ok.png")],
        "meta": ["", ""],
        "error": ["", ""],
    }
    out = fetch_batch(batch)
    assert out["error"][0].startswith("fetch: cannot read nosuchprotocol://bucket/x.png (ValueError: ")
    assert list(out["image_bytes"]) == [b"", b"ok"] and out["error"][1] == ""


def test_non_utf8_file_name_is_lifted_with_an_escaped_id(tmp_path):
    folder = bytes(tmp_path)
    for name in (b"\xff.png", b"good.png", b"caf\xc3\xa9.png"):
        with open(folder + b"/" + name, "wb") as f:
            f.write(name)
    t = folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table
    out = _fetch(t)
    assert list(out["image_id"]) == ["ds/café.png", "ds/good.png", "ds/%FF.png"]  # ordinary ids unchanged
    assert out["uri"][2] == f"{tmp_path}/%FF.png"
    assert list(out["error"]) == ["", "", ""]
    assert list(out["image_bytes"]) == [b"caf\xc3\xa9.png", b"good.png", b"\xff.png"]


def test_non_utf8_file_name_whose_escaped_id_is_taken_is_an_error_row(tmp_path):
    folder = bytes(tmp_path)
    for name in (b"\xff.png", b"%FF.png"):
        with open(folder + b"/" + name, "wb") as f:
            f.write(name)
    out = _fetch(folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table)
    assert out["image_id"][0] == "ds/%FF.png" and out["error"][0] == "" and out["image_bytes"][0] == b"%FF.png"
    assert out["image_id"][1].startswith("ds/%FF.png#")
    assert "%FF.png' is not UTF-8" in out["error"][1] and "rename it" in out["error"][1]


def _coco(tmp_path, doc, **kw):
    (tmp_path / "ds.json").write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return coco_rows(CocoSource(annotations=str(tmp_path / "ds.json"), images="/r", **kw))


@pytest.mark.parametrize(
    "ids, want",
    [
        ([1, 2, 1, 1], ["ds/1", "ds/2", "ds/1#dup2", "ds/1#dup3"]),  # no collision: #dup<row>, as always
        ([1, "1#dup2", 1], ["ds/1", "ds/1#dup2", "ds/1#dup3"]),  # row 2's #dup2 is a real id: next free N
        ([1, 1, "1#dup1"], ["ds/1", "ds/1#dup2", "ds/1#dup1"]),  # a later real id keeps its id too
        ([1, 1, "1#dup1", "1#dup2", 1], ["ds/1", "ds/1#dup3", "ds/1#dup1", "ds/1#dup2", "ds/1#dup4"]),
    ],
)
def test_coco_duplicate_ids_never_take_a_real_id(ids, want, tmp_path):
    images = [{"id": i, "file_name": f"{i}.jpg"} for i in ids]  # one image listed again (_mixed_files)
    rows = _coco(tmp_path, {"images": images}).table.to_pylist()
    assert [r["image_id"] for r in rows] == want
    firsts = [n for n, i in enumerate(ids) if i not in ids[:n]]
    assert [n for n, r in enumerate(rows) if r["error"] == ""] == firsts  # only the repeats are errors
    assert all("appears more than once" in r["error"] for n, r in enumerate(rows) if n not in firsts)


def test_a_coco_id_repeated_with_another_file_lifts_neither_image(tmp_path):
    """Annotations find their image by id alone: a second entry of id 26 with another file had its
    annotation painted onto the first entry's picture, no note (QA). Now every entry of such an id
    fails; an id listed again with the same file is one image (the first keeps its annotations)."""
    images = [
        {"id": 26, "file_name": "dupA.jpg"},
        {"id": 5, "file_name": "five.jpg"},
        {"id": 26, "file_name": "dupB.jpg"},
        {"id": 5, "file_name": "five.jpg"},
        {"id": 9, "file_name": "nine.jpg"},
        {"id": "9", "file_name": "other.jpg"},  # the same id as 9 (its text): it would get 9's annotations
    ]
    anns = [{"id": a, "image_id": i} for a, i in [(28, 26), (29, 26), (30, 5), (31, 9)]]
    rows = _coco(tmp_path, {"images": images, "annotations": anns}).table.to_pylist()
    got = {r["image_id"]: (r["error"], r["uri"]) for r in rows}
    mixed = "appears more than once in the COCO JSON with different file_names: which image its annotations"
    assert mixed in got["ds/26"][0] and got["ds/26"][1] == ""
    assert mixed in got["ds/26#dup2"][0]  # both entries say why (QA: the repeat's reason read differently)
    assert got["ds/5"] == ("", "/r/five.jpg") and "more than once" in got["ds/5#dup3"][0]
    assert mixed in got["ds/9"][0] and mixed in got["ds/9#dup5"][0]
    assert got["ds/9"][0].startswith("source: image id 9 ") and got["ds/9#dup5"][0].startswith("source: image id '9' ")


def test_manifest_duplicate_ids_never_take_a_real_id(tmp_path):
    rows = [
        {"image": "a.jpg", "image_id": "x"},
        {"image": "b.jpg", "image_id": "x#dup2"},
        {"image": "c.jpg", "image_id": "x"},  # would be x#dup2: taken
        {"image": "d.jpg", "image_id": "x"},  # x#dup3 is row 2's now
        {"depth": "no image"},  # m/#row4: a real id below
        {"image": "e.jpg", "image_id": "m/#row4"},
        {"image": "f.jpg", "image_id": "y"},
        {"image": "g.jpg", "image_id": "y"},  # no collision: y#dup7, as always
    ]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    ids = [r["image_id"] for r in t]
    assert ids == ["x", "x#dup2", "x#dup3", "x#dup4", "m/#row4#dup4", "m/#row4", "y", "y#dup7"]
    assert [r["error"] == "" for r in t] == [True, True, False, False, False, True, True, False]
    assert "no `image`" in t[4]["error"] and "more than once" in t[3]["error"]


def test_coco_ids_are_their_text(tmp_path):
    """An annotation belongs to the image whose id it spells the same way, and two entries that spell
    one id are one image (QA: by Python equality, "7" then 7 kept "7" without the int-7 boxes, and
    1 with 1.0 of one file lifted that picture twice with the same boxes)."""
    ids = [[1], 2, {"k": 1}, "7", 7, 1, 1.0, True]
    images = [{"id": i, "file_name": "same.jpg" if i in ("7", 7) else f"{n}.jpg"} for n, i in enumerate(ids)]
    refs = [[1], {"k": 1}, 2, 7, "7", 1, 1.0, True, 1.5]
    anns = [{"id": 10 + n, "image_id": i} for n, i in enumerate(refs)] + [{"id": 99}]  # 1.5, no image_id: orphans
    src = _coco(tmp_path, {"images": images, "annotations": anns}, dataset="ds")
    rows = src.table.to_pylist()
    want_ids = ["ds/[1]", "ds/2", "ds/{'k': 1}", "ds/7", "ds/7#dup4", "ds/1", "ds/1.0", "ds/True"]
    assert [r["image_id"] for r in rows] == want_ids
    got = [[a["id"] for a in json.loads(r["annotations"])] for r in rows]
    assert got == [[10], [12], [11], [13, 14], [13, 14], [15], [16], [17]]
    assert [r["error"] for r in rows[:4] + rows[5:]] == [""] * 7  # one file listed twice: the first is lifted
    assert rows[4]["error"] == "source: image id 7 appears more than once in the COCO JSON"
    assert src.orphan_annotations == 2
    # Another file under "7" and 7: neither can be lifted with the boxes of both
    images[4]["file_name"] = "other.jpg"
    rows = _coco(tmp_path, {"images": images, "annotations": anns}, dataset="ds").table.to_pylist()
    assert "with different file_names" in rows[3]["error"] and "with different file_names" in rows[4]["error"]


@pytest.mark.parametrize("value", ["null", "5", '"abc"', '{"a": {"id": 1}}'])
def test_coco_non_list_annotations_or_categories_are_empty(value, tmp_path):
    doc = f'{{"images": [{{"id": 1, "file_name": "a.jpg"}}], "annotations": {value}, "categories": {value}}}'
    src = _coco(tmp_path, doc, dataset="ds")
    assert src.table.to_pylist()[0]["annotations"] == "[]" and src.categories == [] and src.orphan_annotations == 0


@pytest.mark.parametrize(
    "text, message",
    [
        (b'{"images": [{"id": 1, "file_name": "\xff.jpg"}]}', "not valid JSON .*not UTF-8"),
        (b'{"images": [{"id": 1, "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}]}", "nests too deeply"),
    ],
)
def test_coco_undecodable_json_is_a_source_error(text, message, tmp_path):
    (tmp_path / "ds.json").write_bytes(text)
    with pytest.raises(SourceError, match=message):
        coco_rows(CocoSource(annotations=str(tmp_path / "ds.json"), images="/r"))


def _fetch_within(table, seconds: float = 10.0, **kw):
    """fetch_batch of `table`'s rows in a thread; fails the test if it is still reading after `seconds`
    (a FIFO it opened the blocking way is then given a writer, so that the thread ends)."""
    import threading

    rows = table.to_pylist()
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(fetch_batch({k: [r[k] for r in rows] for k in rows[0]}, **kw)))
    t.start()
    t.join(seconds)
    if t.is_alive():
        for r in rows:
            if r["uri"].endswith("fifo.jpg"):
                with open(r["uri"], "wb"):
                    pass
        t.join()
        pytest.fail(f"fetch_batch still reading after {seconds} s")
    return out


def test_fifos_and_devices_in_a_folder_fail_their_row_unread(tmp_path):
    """A FIFO named x.jpg blocked its batch's fetch for ever (the run stalled, its good images never
    committed); a symlink to /dev/zero read until memory ran out. Neither is read, each says why."""
    import os

    (tmp_path / "good.jpg").write_bytes(b"good")
    os.mkfifo(tmp_path / "fifo.jpg")
    (tmp_path / "null.jpg").symlink_to("/dev/null")  # a device, as /dev/zero is (which the old code read for ever)
    t = folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table
    out = _fetch_within(t)
    assert list(out["image_id"]) == ["ds/fifo.jpg", "ds/good.jpg", "ds/null.jpg"]
    assert list(out["image_bytes"]) == [b"", b"good", b""]
    assert out["error"][0] == f"fetch: unreadable file {tmp_path}/fifo.jpg (a FIFO, not a regular file)"
    assert out["error"][1] == ""
    assert out["error"][2] == f"fetch: unreadable file {tmp_path}/null.jpg (a character device, not a regular file)"


def test_a_file_over_the_size_cap_fails_its_row_unread(tmp_path):
    from pipeline.sources import DEFAULT_MAX_FILE_BYTES, max_file_bytes

    # The cap fits a 100 MP image stored uncompressed at 16-bit RGBA (or a float64 depth map), plus headers.
    assert DEFAULT_MAX_FILE_BYTES == max_file_bytes(100_000_000) == 800_000_000 + (16 << 20)
    with open(tmp_path / "huge.jpg", "wb") as f:
        f.truncate(DEFAULT_MAX_FILE_BYTES + 1)  # sparse: no disk used
    (tmp_path / "small.jpg").write_bytes(b"x" * 1000)
    fs = fsspec.filesystem("memory")
    fs.pipe("/capped/big.jpg", b"y" * 1001)
    fs.pipe("/capped/small.jpg", b"y" * 1000)
    t = folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table
    out = _fetch_within(t)
    assert out["error"][0].startswith(f"fetch: file {tmp_path}/huge.jpg is too large to be an image: 816,777,217 bytes")
    assert "raise decode.max_pixels" in out["error"][0] and out["image_bytes"][0] == b""
    assert out["error"][1] == "" and out["image_bytes"][1] == b"x" * 1000
    small = _fetch_within(t, max_bytes=999)
    assert "small.jpg is too large to be an image: 1,000 bytes, over the 999 bytes" in small["error"][1]
    mem = _fetch_within(folder_rows(FolderSource(path="memory://capped", dataset="m")).table, max_bytes=1000)
    assert "big.jpg is too large" in mem["error"][0] and list(mem["error"][1:]) == [""]
    assert list(mem["image_bytes"]) == [b"", b"y" * 1000]


def test_a_folder_source_leaves_out_other_lift3d_roots_inside_it(tmp_path):
    """A folder of photos holding another run's root lifted that root's depth.png files as photos (QA).
    A run.json beside `_commits/` or `scenes/` marks a root; a lone run.json (someone's file) does not."""
    files = ["a.jpg", "old/run.json", "old/_commits/k.parquet", "old/scenes/ab/x/depth.png", "old/keep.jpg",
             "other/run.json", "other/p.png", "deep/r/run.json", "deep/r/scenes/cd/y/depth.png",
             "tool/run.json", "tool/scenes/kitchen/c.jpg"]  # fmt: skip
    for name in files:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b'{"config_hash": "0123"}' if name.endswith("run.json") else b"img")
    (tmp_path / "tool" / "run.json").write_text('{"note": "a photo tool\'s settings"}')  # not lift3d's (QA)
    rows = folder_rows(FolderSource(path=str(tmp_path), dataset="ds"))
    assert [r["image_id"] for r in rows.table.to_pylist()] == [
        "ds/a.jpg",
        "ds/other/p.png",
        "ds/tool/scenes/kitchen/c.jpg",
    ]
    assert rows.notes == [
        f"note: source.path {tmp_path} holds lift3d output root(s) (deep/r, old): their files are not lifted as "
        "photos (3 left out)"
    ]
    with pytest.raises(SourceError, match="is a lift3d output root .*give the folder of the images"):
        folder_rows(FolderSource(path=str(tmp_path / "old")))  # a root itself, never emptied silently


def test_a_folder_source_leaves_out_an_output_root_inside_it(tmp_path):
    """`source.path: imgs` with `output: imgs/out` lifted its own scenes on every rerun (2, 4, 6 images:
    `imgs/out/scenes/.../depth.png`). The output root's files are no photos: left out, with a note."""
    for name in ("a.jpg", "sub/b.jpg", "out/scenes/x/depth.png", "outer/c.jpg", "out.jpg"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"img")
    src = FolderSource(path=str(tmp_path), dataset="ds")
    rows = folder_rows(src, output=str(tmp_path / "out"))
    assert [r["image_id"] for r in rows.table.to_pylist()] == [
        "ds/a.jpg",
        "ds/out.jpg",
        "ds/outer/c.jpg",
        "ds/sub/b.jpg",
    ]
    note = f"note: the output root {tmp_path}/out lies inside source.path {tmp_path}: its files are not lifted"
    assert rows.notes == [note + " as photos (1 left out)"]
    for elsewhere in (str(tmp_path.parent / "out"), "memory://out", None):  # outside it: every file, no note
        rows = folder_rows(src, output=elsewhere)
        assert rows.table.num_rows == 5 and rows.notes == []
    with pytest.raises(SourceError, match="is the folder source.path .* itself"):
        folder_rows(src, output=str(tmp_path) + "/")
    link = tmp_path.parent / f"{tmp_path.name}-link"  # the same folder spelled through a symlink (QA)
    link.symlink_to(tmp_path)
    assert folder_rows(src, output=str(link / "out")).table.num_rows == 4
    assert folder_rows(FolderSource(path=str(link), dataset="ds"), output=str(tmp_path / "out")).table.num_rows == 4
    fs = fsspec.filesystem("memory")
    fs.pipe("/bkt/imgs/a.jpg", b"1")
    fs.pipe("/bkt/imgs/run/scenes/x/depth.png", b"2")
    rows = folder_rows(FolderSource(path="memory://bkt/imgs"), output="memory://bkt/imgs/run")
    assert [r["image_id"] for r in rows.table.to_pylist()] == ["imgs/a.jpg"] and len(rows.notes) == 1


def test_parquet_rle_counts_as_bytes_are_their_ascii_text(tmp_path):
    """pycocotools.mask.encode gives `counts` as bytes: a Parquet manifest built from it ended the run at
    planning with a 70-line `bytes is not JSON serializable` traceback. ASCII bytes are the RLE string."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq
    from pycocotools import mask as mask_utils

    m = np.zeros((48, 64), np.uint8)
    m[10:30, 10:40] = 1
    rle = mask_utils.encode(np.asfortranarray(m))
    assert isinstance(rle["counts"], bytes)
    ann = {"id": 1, "category_id": 1, "bbox": [10.0, 10.0, 30.0, 20.0], "segmentation": {"size": [48, 64]}}
    rows = [
        {"image": "a.png", "annotations": [{**ann, "segmentation": {**ann["segmentation"], "counts": rle["counts"]}}]},
        {"image": "b.png", "annotations": [{**ann, "segmentation": {**ann["segmentation"], "counts": b"\x00\xff"}}]},
        {"image": "c.png", "annotations": []},
    ]
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "m.parquet")
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.parquet"))).table.to_pylist()
    (got,) = json.loads(t[0]["annotations"])
    assert got["segmentation"]["counts"] == rle["counts"].decode("ascii") and t[0]["error"] == ""
    assert mask_utils.decode({"size": [48, 64], "counts": got["segmentation"]["counts"]}).sum() == m.sum()
    assert t[1]["error"].startswith("source: column `annotations` holds bytes that are not ASCII text (b'\\x00\\xff')")
    assert t[2]["error"] == "" and t[2]["annotations"] == "[]"


def test_lone_surrogates_in_manifest_and_coco_names_are_escaped_ids_read_by_their_bytes(tmp_path):
    """json.dumps writes a file name os.listdir read from bytes that are not UTF-8 as "\\udcff". One such
    name in a manifest's `image` or `image_id`, or a COCO file_name, refused the whole dataset with a bare
    "surrogates not allowed". As in the folder source: its id spells the bytes %XX, its file is read."""
    with open(bytes(tmp_path) + b"/bad-\xff.png", "wb") as f:
        f.write(b"bad")
    (tmp_path / "good.png").write_bytes(b"good")
    rows = [
        {"image": "good.png", "depth": "bad-\udcff.png"},
        {"image": "bad-\udcff.png"},
        {"image": "good.png", "image_id": "frame-\udcff"},
    ]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = _fetch(manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table)
    assert list(out["image_id"]) == ["m/good.png", "m/bad-%FF.png", "frame-%FF"]
    assert out["uri"][1] == f"{tmp_path}/bad-%FF.png" and list(out["error"]) == ["", "", ""]
    assert list(out["image_bytes"]) == [b"good", b"bad", b"good"] and out["depth_bytes"][0] == b"bad"
    images = [
        {"id": 1, "file_name": "good.png"},
        {"id": 2, "file_name": "bad-\udcff.png"},
        {"id": "x\udcff", "file_name": "good.png"},
    ]
    (tmp_path / "c.json").write_text(json.dumps({"images": images}))
    out = _fetch(coco_rows(CocoSource(annotations=str(tmp_path / "c.json"), images=str(tmp_path))).table)
    assert list(out["image_id"]) == ["c/1", "c/2", "c/x%FF"] and list(out["error"]) == ["", "", ""]
    assert out["uri"][1] == f"{tmp_path}/bad-%FF.png" and list(out["image_bytes"]) == [b"good", b"bad", b"good"]
    assert json.loads(out["meta"][1])["file_name"] == "bad-\udcff.png"


def test_coco_entries_that_give_no_image_and_orphan_annotations_are_noted(tmp_path):
    """Entries without an `id` or that are no object were dropped with no word ("of 30 in the source"
    for 33 entries), and `lift3d run` never told of annotations whose image_id matched no image."""
    images = [{"id": 1, "file_name": "a.jpg"}, {"file_name": "b.jpg"}, "c.jpg", None, {"id": 2, "file_name": "d.jpg"}]
    anns = [{"id": 1, "image_id": 1}, {"id": 2, "image_id": "1.0"}, {"id": 3, "image_id": 7}, "junk"]
    src = _coco(tmp_path, {"images": images, "annotations": anns})
    where = f"source.annotations ({tmp_path}/ds.json)"
    assert src.table.num_rows == 2 and src.orphan_annotations == 2
    assert src.notes == [
        f"note: {where}: 3 of its 5 `images` entries give no image: 1 without an `id` (images[1]); "
        "2 not an object (images[2], images[3])",
        f"note: {where}: 2 annotation(s) name an image_id that no image has (the first: annotations[1], "
        "image_id '1.0'); they belong to no image and are not used",
        f"note: {where}: 1 `annotations` entries are not objects and are not used",
    ]
    assert _coco(tmp_path, {"images": images[:1], "annotations": anns[:1]}).notes == []
    # `annotations` or `categories` of another type were read as none, without a word (QA)
    odd = _coco(tmp_path, {"images": images[:1], "annotations": {"oops": 1}, "categories": "x"})
    assert odd.notes == [
        f"note: {where}: its `annotations` is an object, not a list: no annotations are read from it",
        f"note: {where}: its `categories` is a string, not a list: no categories are read from it",
    ]
    assert _coco(tmp_path, {"images": images[:1], "annotations": None}).notes == []  # null: none, as absent


def test_a_manifest_image_that_is_no_path_is_refused_or_fails_its_row(tmp_path):
    """A Parquet `image` column of bytes, or of Hugging Face {bytes, path} structs, was str()-ed into a
    ~2 KB id and a "missing file". A whole column of image data is refused; a JSON row's object fails."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    png = b"\x89PNG\r\n\x1a\n" + b"\0" * 2000
    pq.write_table(pa.Table.from_pylist([{"image": png}]), tmp_path / "raw.parquet")
    pq.write_table(pa.Table.from_pylist([{"image": {"bytes": png, "path": "a.png"}}]), tmp_path / "hf.parquet")
    with pytest.raises(SourceError, match=r"raw.parquet: its column `image` is binary: image bytes, not paths"):
        manifest_rows(ManifestSource(path=str(tmp_path / "raw.parquet")))
    with pytest.raises(SourceError, match=r"hf.parquet: its column `image` is struct<bytes: binary, path: string>"):
        manifest_rows(ManifestSource(path=str(tmp_path / "hf.parquet")))
    rows = [{"image": "a.png"}, {"image": {"path": "a.png"}}, {"image": ["a.png"]}, {"image": 7}]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [r["image_id"] for r in t] == ["m/a.png", "m/#row1", "m/#row2", "m/#row3"]
    assert t[0]["error"] == ""
    want = "source: `image` must be a path or URL string; got {} (lift3d reads images from files)"
    assert [r["error"] for r in t[1:]] == [want.format(g) for g in ("an object with keys path", "list", "int")]


def test_a_manifest_that_cannot_be_read_is_named_in_the_refusal(tmp_path):
    """A broken .json manifest printed only "Expecting value: line 1 column 1 (char 0)", a corrupt
    Parquet one an Arrow error naming no file, and a folder given as the manifest IsADirectoryError
    with exit 1 (QA): each is a SourceError (exit 2) that names the file."""
    bad_json = tmp_path / "m.json"
    bad_json.write_text("not json")
    bad_parquet = tmp_path / "m.parquet"
    bad_parquet.write_bytes(b"PAR1 not really")
    (tmp_path / "dir.jsonl").mkdir()
    cases = [
        (bad_json, f"source.path: {bad_json} is not valid JSON (Expecting value"),
        (bad_parquet, f"source.path: {bad_parquet} is not a readable Parquet file"),
        (tmp_path / "dir.jsonl", f"source.path: {tmp_path / 'dir.jsonl'} is a folder, not a manifest file"),
    ]
    for path, message in cases:
        with pytest.raises(SourceError) as e:
            manifest_rows(ManifestSource(path=str(path)))
        assert str(e.value).startswith(message), str(e.value)


def test_a_jsonl_line_that_is_no_json_fails_as_its_row_and_the_others_are_lifted(tmp_path):
    """One line cut short (a crashed writer) refused a whole manifest: every other row was lost to the
    run. It is a failed row with its line number and text; a file no line of which parses is refused."""
    lines = ['{"image": "a.png"}', '{"image": "b.png", "depth": ', "", '{"image": "c.png"}', "not json"]
    (tmp_path / "m.jsonl").write_text("\n".join(lines) + "\n")
    got = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl")))
    t = got.table.to_pylist()
    assert [r["image_id"] for r in t] == ["m/a.png", "m/#row1", "m/c.png", "m/#row3"]
    assert [r["error"] for r in t][::2] == ["", ""]
    assert t[1]["error"] == (
        "source: line 2 of the manifest is not valid JSON (Expecting value at column 29): "
        '\'{"image": "b.png", "depth":\''
    )
    assert t[3]["error"].startswith("source: line 5 of the manifest is not valid JSON (Expecting value at column 1)")
    assert got.notes == [
        f"note: source.path '{tmp_path / 'm.jsonl'}': 2 of its 4 rows are not valid JSON (line 2, line 5); "
        "each fails as its own row (m/#row1, m/#row3), the others are lifted"
    ]
    (tmp_path / "n.jsonl").write_text("image,depth\na.png,d.png\n")  # a CSV by another name
    with pytest.raises(
        SourceError, match=r"n.jsonl: line 1 is not valid JSON \(Expecting value at column 1\); none of"
    ):
        manifest_rows(ManifestSource(path=str(tmp_path / "n.jsonl")))


def test_a_jsonl_line_that_is_not_utf8_fails_as_its_row(tmp_path):
    """One byte that is not UTF-8 refused the whole manifest, naming its offset in bytes (QA). In JSON Lines
    it fails its line's row; a CSV or a .json manifest (one text) is refused naming the line."""
    (tmp_path / "m.jsonl").write_bytes(b'\xef\xbb\xbf{"image": "a.png"}\n{"image_id": "caf\xe9", "image": "b.png"}\n\n')
    got = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl")))
    t = got.table.to_pylist()
    assert [r["image_id"] for r in t] == ["m/a.png", "m/#row1"] and t[0]["error"] == ""
    assert t[1]["error"] == (
        "source: line 2 of the manifest is not UTF-8 text (byte 0xe9, the line's byte 18: invalid continuation byte): "
        '\'{"image_id": "caf\\\\xe9", "image": "b.png"}\''
    )
    assert "1 of its 2 rows is not UTF-8 (line 2)" in got.notes[0]
    (tmp_path / "m.jsonl").write_bytes(b'{"image": "a.png"}\n{"image": \n{"image": "\xe9"}\n')
    got = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl")))
    assert "2 of its 3 rows are not valid JSON or UTF-8 (line 2, line 3)" in got.notes[0], got.notes
    (tmp_path / "m.csv").write_bytes(b"image\na.png\n\xe9.png\n")
    with pytest.raises(SourceError, match=r"m.csv is not UTF-8 text \(line 3, byte 0xe9: invalid continuation"):
        manifest_rows(ManifestSource(path=str(tmp_path / "m.csv")))
    (tmp_path / "m.csv").write_bytes(b"\xef\xbb\xbfimage\na.png\n\xe9.png\n")  # after a BOM too (review)
    with pytest.raises(SourceError, match=r"m.csv is not UTF-8 text \(line 3, byte 0xe9: invalid continuation"):
        manifest_rows(ManifestSource(path=str(tmp_path / "m.csv")))


def test_a_jsonl_string_may_hold_unicode_line_separators(tmp_path):
    """str.splitlines cut a row at U+2028 / U+0085 inside a caption (valid JSON as it stands): lines end at \\n."""
    rows = [{"image": "a.png", "caption": "one\u2028two\x85three"}, {"image": "b.png"}]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r, ensure_ascii=False) + "\r\n" for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [(r["image_id"], r["error"]) for r in t] == [("m/a.png", ""), ("m/b.png", "")]
    assert json.loads(t[0]["meta"])["caption"] == "one\u2028two\x85three"


def test_a_manifest_that_is_a_fifo_is_refused_unread(tmp_path):
    """fetch refuses FIFOs; a manifest or COCO JSON that is one blocked the driver's read for ever."""
    import os

    fifo = tmp_path / "frames.jsonl"
    os.mkfifo(fifo)
    with pytest.raises(SourceError, match="is a FIFO, not a regular file"):
        manifest_rows(ManifestSource(path=str(fifo)))
    coco = tmp_path / "instances.json"
    os.mkfifo(coco)
    with pytest.raises(SourceError, match="is a FIFO, not a regular file"):
        coco_rows(CocoSource(annotations=str(coco), images=str(tmp_path)))


def test_a_local_read_asks_for_the_files_size_not_the_cap(tmp_path):
    """read(max_bytes + 1) had every fetch ask for an 816 MiB buffer, so under an address-space limit
    (ulimit -v, overcommit off) every image failed with a MemoryError."""
    import tracemalloc

    from pipeline.sources import _read_local

    f = tmp_path / "a.jpg"
    f.write_bytes(b"x" * 100_000)
    tracemalloc.start()
    try:
        data = _read_local(str(f), str(f), 816 << 20)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert data == b"x" * 100_000 and peak < 1 << 20


def test_a_folder_or_binary_file_as_coco_json_or_categories_is_refused_naming_the_field(tmp_path):
    """A folder given as source.annotations or source.categories ended with a bare IsADirectoryError
    and exit 1; a categories file that is not UTF-8 with a bare codec error (QA)."""
    (tmp_path / "m").mkdir()
    with pytest.raises(SourceError, match="source.annotations: .*/m is a folder, not a COCO JSON file"):
        coco_rows(CocoSource(annotations=str(tmp_path / "m"), images=str(tmp_path)))
    manifest = tmp_path / "f.jsonl"
    manifest.write_text(json.dumps({"image": "a.jpg"}) + "\n")
    with pytest.raises(SourceError, match="source.categories: cannot read .*IsADirectoryError"):
        manifest_rows(ManifestSource(path=str(manifest), categories=str(tmp_path / "m")))
    (tmp_path / "cats.json").write_bytes(b"\x8a\xff\x00 not text")
    with pytest.raises(SourceError, match="source.categories: cannot read .*cats.json.*UnicodeDecodeError"):
        manifest_rows(ManifestSource(path=str(manifest), categories=str(tmp_path / "cats.json")))


def test_broken_rows_fail_under_their_own_names(tmp_path):
    """QA: a COCO `file_name: null` was read as the file `None` ("fetch: missing file …/None"), and a
    manifest row naming its image_id but no image failed as `<dataset>/#row<n>`. A broken row naming
    a real row's id never takes it from the real one."""
    from pipeline.coco_index import build_index, index_rows

    coco = {
        "images": [{"id": 1, "file_name": None}, {"id": 2, "file_name": 123}, {"id": 3, "file_name": "c.jpg"}],
        "annotations": [],
        "categories": [{"id": 1, "name": "x"}],
    }
    (tmp_path / "c.json").write_text(json.dumps(coco))
    build_index(str(tmp_path / "c.json"), str(tmp_path), str(tmp_path / "idx"), progress=False)
    for t in (
        coco_rows(CocoSource(annotations=str(tmp_path / "c.json"), images=str(tmp_path))).table,
        index_rows(str(tmp_path / "idx")).table,  # the same rules
    ):
        errors = {r["image_id"]: r["error"] for r in t.to_pylist()}
        assert errors == {
            "c/1": "source: image has no file_name",
            "c/2": "source: file_name must be text, got 123",
            "c/3": "",
        }
    rows = [{"image_id": "bad7", "image": None}, {"image": "a.jpg", "image_id": "a"}, {"image_id": "a"}]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [r["image_id"] for r in t] == ["bad7", "a", "a#dup2"]  # #dup<row>, as every repeat
    assert "no `image`" in t[0]["error"] and t[1]["error"] == "" and "no `image`" in t[2]["error"]


def test_folder_source_follows_symlinked_folders_once_and_never_back_in(tmp_path):
    """A symlinked subfolder (`train -> /mnt/disk/train`) is walked like a real one: fsspec's find did not
    descend into it, so its images were left out without a word (QA). A link into the folder's own tree,
    to a folder above it, or a second link to a folder already walked is not followed (its images would
    be lifted twice, or the walk would not end), and a note counts them; links to files, dangling links
    and links that loop on themselves are listed as files (reading them fails that image, with why)."""
    photos, disk = tmp_path / "photos", tmp_path / "disk"
    (photos / "real").mkdir(parents=True)
    (photos / "real" / "a.jpg").write_bytes(b"1")
    (disk / "train" / "deep").mkdir(parents=True)
    (disk / "train" / "b.jpg").write_bytes(b"2")
    (disk / "train" / "deep" / "c.jpg").write_bytes(b"3")
    (disk / "other.jpg").write_bytes(b"4")  # beside the linked folder, not under it: never listed
    (photos / "train").symlink_to(disk / "train")
    (photos / "train_again").symlink_to(disk / "train")  # the same folder a second time
    (photos / "real_again").symlink_to(photos / "real")  # into the folder's own tree
    (photos / "real" / "up").symlink_to(photos)  # a loop to a folder above
    (disk / "train" / "deep" / "back").symlink_to(disk / "train")  # a loop inside the linked tree
    (photos / "gone.jpg").symlink_to(tmp_path / "missing.jpg")
    (photos / "self.jpg").symlink_to(photos / "self.jpg")
    rows = folder_rows(FolderSource(path=str(photos), dataset="ds"))
    assert sorted(r["image_id"] for r in rows.table.to_pylist()) == [
        "ds/gone.jpg",
        "ds/real/a.jpg",
        "ds/self.jpg",
        "ds/train/b.jpg",
        "ds/train/deep/c.jpg",
    ]
    (note,) = rows.notes
    assert note.startswith(
        "note: 4 symlinked folder(s) under source.path not followed (real/up, real_again, train/deep/back and 1 more)"
    )
    # The folder itself given through a link: the same files, under the link's path.
    link = tmp_path / "photos-link"
    link.symlink_to(photos)
    again = folder_rows(FolderSource(path=str(link), dataset="ds"))
    assert sorted(r["image_id"] for r in again.table.to_pylist()) == sorted(
        r["image_id"] for r in rows.table.to_pylist()
    )
    assert all(r["uri"].startswith(str(link) + "/") for r in again.table.to_pylist())


def test_manifest_image_id_that_is_not_text_or_an_integer_fails_its_row(tmp_path):
    """A list or mapping as image_id became its Python repr (`[1, 2]`, a scene folder `_1__2_-...`, QA):
    the row fails as `<dataset>/#row<n>`, and the others keep their ids."""
    rows = [
        {"image": "a.png", "image_id": [1, 2]},
        {"image": "b.png", "image_id": {"a": 1}},
        {"image": "c.png", "image_id": True},
        {"image": "d.png", "image_id": 7},
        {"image": "e.png", "image_id": "cam/e"},
        {"image_id": [3]},  # no image either: one reason
        {"image": "f.png", "image_id": 0},  # frames numbered from 0: 0 is its id (it took the path's)
        {"image": "g.png", "image_id": ""},  # no id: the path's
    ]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [r["image_id"] for r in t] == ["m/#row0", "m/#row1", "m/#row2", "7", "cam/e", "m/#row5", "0", "m/g.png"]
    assert [r["error"] for r in t[:3]] == [
        "source: image_id must be text or an integer, got [1, 2]",
        'source: image_id must be text or an integer, got {"a": 1}',
        "source: image_id must be text or an integer, got true",
    ]
    assert not t[3]["error"] and not t[4]["error"]
    assert t[5]["error"] == "source: image_id must be text or an integer, got [3]"


def test_a_row_with_an_unusable_id_never_takes_a_good_rows_id(tmp_path):
    """QA: a row with image_id 1.5 took its image's path id, and the good row of the same image after it
    (image_id "", so the path's id too) failed as its duplicate and was never lifted. It fails as its row
    (`#row<n>`): under its path's id it took a `#dup` suffix, which read as a repeated id (QA). A real id
    `m/#row0` keeps it, and the broken row takes the `#dup`."""
    rows = [{"image": "a.png", "image_id": 1.5}, {"image": "a.png", "image_id": ""}, {"image": "b.png"}]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [(r["image_id"], r["error"]) for r in t] == [
        ("m/#row0", "source: image_id must be text or an integer, got 1.5"),
        ("m/a.png", ""),
        ("m/b.png", ""),
    ]
    rows.append({"image": "c.png", "image_id": "m/#row0"})
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    assert [r["image_id"] for r in t] == ["m/#row0#dup0", "m/a.png", "m/b.png", "m/#row0"]


def test_a_coco_results_file_given_as_annotations_is_named_for_what_it_is():
    """QA: mmpose's detections file (the COCO results format, a bare list) as source.annotations read only
    "a COCO JSON needs an `images` list"; it says it is a list of detections and what to give instead."""
    from tests.rgbd_frames import shared_data_or_skip

    det = shared_data_or_skip() / "mmpose_coco_tests" / "test_coco_det_AP_H_56.json"
    with pytest.raises(SourceError) as e:
        coco_rows(CocoSource(annotations=str(det), images=str(det.parent)))
    assert str(e.value).startswith(
        "source.annotations: a COCO JSON needs an `images` list; this is a list of detections"
    )


def test_a_missing_depth_file_is_named_as_the_depth_not_the_image(tmp_path):
    """QA: a row whose depth file is missing failed as "fetch: missing file <depth path>", read as the
    image's; the column naming the file now says which."""
    (tmp_path / "rgb.png").write_bytes(b"img")
    rows = [{"image": "rgb.png", "depth": "gone.png", "depth_scale": 1000}, {"image": "nope.png"}]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    out = fetch_batch({k: [r[k] for r in t] for k in t[0]})
    assert out["error"][0] == f"fetch: missing depth file {tmp_path}/gone.png"
    assert out["error"][1] == f"fetch: missing file {tmp_path}/nope.png"
    assert out["depth_bytes"][0] == b""


def test_a_dangling_symlink_is_a_broken_symlink_not_a_missing_file(tmp_path):
    (tmp_path / "a.png").symlink_to(tmp_path / "moved" / "a.png")
    rows = folder_rows(FolderSource(path=str(tmp_path), dataset="ds")).table.to_pylist()
    out = fetch_batch({k: [r[k] for r in rows] for k in rows[0]})
    assert (
        out["error"][0] == f"fetch: broken symlink {tmp_path}/a.png (to {tmp_path}/moved/a.png, which does not exist)"
    )


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_source_file_that_cannot_be_read_says_why_and_names_its_field(tmp_path):
    """An ftp:// manifest ended the run as a bug (FTPFileSystem built without the URL's host: TypeError,
    exit 3), and an HTTP server that refused the connection read as "manifest not found" (QA)."""
    port = _closed_port()
    with pytest.raises(SourceError, match=rf"source.path: cannot read ftp://127.0.0.1:{port}/f.jsonl \(Connection"):
        manifest_rows(ManifestSource(path=f"ftp://127.0.0.1:{port}/f.jsonl"))
    with pytest.raises(SourceError, match=rf"source.path: cannot read http://127.0.0.1:{port}/f.jsonl \(Client"):
        manifest_rows(ManifestSource(path=f"http://127.0.0.1:{port}/f.jsonl"))
    with pytest.raises(SourceError, match=rf"source.annotations: cannot read ftp://127.0.0.1:{port}/i.json \("):
        coco_rows(CocoSource(annotations=f"ftp://127.0.0.1:{port}/i.json", images="/r"))
    # an image row's ftp:// URL is that image's failure, with the URL's host asked
    rows = {"image_id": ["a"], "uri": [f"ftp://127.0.0.1:{port}/x.png"], "error": [""], "meta": ["{}"]}
    out = fetch_batch(rows)
    assert "ConnectionRefusedError" in out["error"][0] and "TypeError" not in out["error"][0], out["error"]


def test_a_manifest_name_whose_escaped_id_is_another_files_asks_for_a_rename(tmp_path):
    """`a\\xff.png` (id `m/a%FF.png`) and `a%FF.png`: the file with the good name failed as the other's
    duplicate ("appears more than once", QA). As for a folder, the name that is not UTF-8 fails as
    `<id>#<8 hex>` asking for a rename, whichever row comes first; the same file twice is a repeat."""
    rows = [{"image": "a\udcff.png"}, {"image": "a%FF.png"}, {"image": "a\udcff.png"}]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    t = manifest_rows(ManifestSource(path=str(tmp_path / "m.jsonl"))).table.to_pylist()
    ids = [r["image_id"] for r in t]
    assert ids[1] == "m/a%FF.png" and t[1]["error"] == ""
    assert re.fullmatch(r"m/a%FF\.png#[0-9a-f]{8}", ids[0]) and ids[2] == f"{ids[0]}#dup2"
    assert t[2]["error"] == f"source: image_id {ids[0]!r} appears more than once"  # the repeat is a repeat
    assert t[0]["error"].endswith(
        "is not UTF-8 (%XX: its undecodable bytes) and its id would be another file's; rename it"
    )
