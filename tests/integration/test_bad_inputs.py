"""The bad-input corpus: every broken file and annotation there is, through the real pipeline.

Each valid image is lifted; each invalid one is recorded with a specific reason; nothing is
written outside the output root; the job exits 0 and lists the failures; a second run makes no
new attempt on them unless --retry-failed is given."""

import io
import json
import math
import os
import zlib

import numpy as np
import pytest
import yaml
from PIL import Image
from typer.testing import CliRunner

from operators.stages.base import is_unexpected
from pipeline.cli import app
from pipeline.commits import CommitLog
from pipeline.storage import open_root
from pipeline.writer import load_scene

RGB = (np.indices((48, 64)).sum(0)[..., None] * [3, 5, 7] % 255).astype(np.uint8)


def _save(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


def _bomb() -> bytes:
    png = bytearray(_save(Image.fromarray(np.zeros((2, 2, 3), np.uint8)), "PNG"))
    png[16:24] = (100_000).to_bytes(4, "big") * 2
    png[29:33] = zlib.crc32(bytes(png[12:29])).to_bytes(4, "big")
    return bytes(png)


def _rotated() -> bytes:
    img = Image.fromarray(RGB)
    exif = img.getexif()
    exif[0x0112] = 6
    return _save(img, "JPEG", exif=exif.tobytes())


GOOD = {
    "good.jpg": lambda: _save(Image.fromarray(RGB), "JPEG"),
    "rotated.jpg": _rotated,
    "gray.png": lambda: _save(Image.fromarray(RGB[..., 0]), "PNG"),
    "rgba.png": lambda: _save(Image.fromarray(np.dstack([RGB, RGB[..., :1]])), "PNG"),
    "palette.png": lambda: _save(Image.fromarray(RGB).convert("P"), "PNG"),
    "png16.png": lambda: _save(Image.fromarray(RGB[..., 0].astype(np.uint16) * 250), "PNG"),
    "cmyk.jpg": lambda: _save(Image.fromarray(RGB).convert("CMYK"), "JPEG"),
    "wrong_ext.png": lambda: _save(Image.fromarray(RGB), "JPEG"),  # a JPEG named .png
}
BAD = {
    "empty.jpg": (lambda: b"", "empty file"),
    "truncated.jpg": (lambda: _save(Image.fromarray(RGB), "JPEG")[:300], "truncated"),
    "text.jpg": (lambda: b"not an image at all\n" * 10, "not a decodable image"),
    "tiny.png": (lambda: _save(Image.fromarray(np.zeros((1, 1, 3), np.uint8)), "PNG"), "too small"),
    "bomb.png": (_bomb, "over the limit"),
}


@pytest.fixture
def corpus(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    entries, anns = [], []
    for n, (name, make) in enumerate(GOOD.items(), 1):
        (images / name).write_bytes(make())
        entries.append({"id": n, "file_name": name, "width": 64, "height": 48})
    for name, (make, _) in BAD.items():
        (images / name).write_bytes(make())
        entries.append({"id": len(entries) + 1, "file_name": name, "width": 64, "height": 48})
    (images / "dir.jpg").mkdir()  # a path that cannot be read as a file
    os.mkfifo(images / "fifo.jpg")  # opened the plain way, it blocked its batch for ever (the run stalled)
    hostile = {
        "dir.jpg": "unreadable file",
        "fifo.jpg": "images/fifo.jpg (a FIFO, not a regular file)",
        "missing.jpg": "missing file",
        "../../etc/passwd": "escapes the image root",
        "/etc/hostname": "escapes the image root",
    }
    for name in hostile:
        entries.append({"id": len(entries) + 1, "file_name": name, "width": 64, "height": 48})
    entries.append({"id": 1, "file_name": "good.jpg", "width": 64, "height": 48})  # duplicated id
    poly = [[10, 10, 40, 10, 40, 30, 10, 30]]
    anns = [
        {"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 30, 20], "segmentation": poly, "iscrowd": 0},
        {"id": 2, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5], "segmentation": [[1, 1, 5, 5]], "iscrowd": 0},
        {"id": 3, "image_id": 1, "category_id": 1, "bbox": [1, 1, 5, 5], "iscrowd": 0,
         "segmentation": {"size": [10, 10], "counts": [0, 100]}},
        {"id": 4, "image_id": 1, "category_id": 999, "bbox": [1, 1, 5, 5], "segmentation": poly, "iscrowd": 0},
        {"id": 5, "image_id": 1, "category_id": 1, "bbox": [math.nan, 1, 5, 5], "segmentation": [], "iscrowd": 0},
        {"id": 6, "image_id": 4242, "category_id": 1, "bbox": [1, 1, 5, 5], "segmentation": [], "iscrowd": 0},
    ]  # fmt: skip
    coco = {"images": entries, "annotations": anns, "categories": [{"id": 1, "name": "thing"}]}
    (tmp_path / "instances.json").write_text(json.dumps(coco))
    expected = {}
    for e in entries[len(GOOD) : -1]:  # the bad files and hostile names (the last entry is the duplicate)
        name = e["file_name"]
        reason = BAD[name][1] if name in BAD else hostile.get(name)
        expected[f"instances/{e['id']}"] = reason
    expected[f"instances/1#dup{len(entries) - 1}"] = "appears more than once"  # its row number
    return tmp_path, expected


def _tree(folder, skip):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if skip not in p.parts)


def test_bad_input_corpus(ray_local, corpus):
    root_dir, expected = corpus
    out = root_dir / "out"
    cfg = {
        "source": {"type": "coco", "annotations": str(root_dir / "instances.json"), "images": str(root_dir / "images")},
        "stages": {
            "intrinsics": {"backend": "default_fov", "options": {"fov_deg": 60}},
            # constant depth from the test backend (a model actor on real Ray; no weights needed)
            "metric_depth": {"backend": "crashtest", "options": {"depth_m": 2.5}, "resources": {"num_cpus": 0.5}},
            "gravity": {"backend": "input", "options": {"value": [0, 1, 0]}},
        },
        "output": str(out),
        "ray": {"rows_per_block": 4, "stall_timeout_s": 120},  # a fetch that blocks fails the test, not hangs it
    }
    f = root_dir / "run.yaml"
    f.write_text(yaml.safe_dump(cfg))
    before = _tree(root_dir, "out")
    cli = CliRunner()
    res = cli.invoke(app, ["run", str(f), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert f"lifted {len(GOOD)} scene(s), {len(expected)} failed" in res.output
    assert "failed ×" in res.output
    assert _tree(root_dir, "out") == before and out.is_dir()  # nothing written outside the output root

    root = open_root(str(out))
    state = CommitLog(root).load()
    assert state.done == {f"instances/{i}" for i in range(1, len(GOOD) + 1)}
    for image_id, reason in expected.items():
        assert reason in state.failed[image_id], (image_id, state.failed[image_id])
    # Every one of them is the image's own fault: none would count towards ray.max_error_streak.
    assert not {k: r for k, r in state.failed.items() if is_unexpected(r)}
    scene = load_scene(root, "instances/1")
    skipped = {s["annotation"]: s["reason"] for s in scene["camera"]["skipped_annotations"]}
    assert set(skipped) == {1, 2, 3, 4}  # ann 0 is good; 1: <3 points, 2: RLE size, 3: category, 4: NaN
    assert len(scene["objects"]) == 1 and scene["objects"][0]["n_points"] > 100
    # The run and status say so: the image was lifted, so its failures did not (QA: a half-broken
    # annotation file gave a clean-looking run).
    line = "annotations skipped: 4 in 1 lifted scene(s), not lifted (each scene's camera.json names them"
    assert line in res.output, res.output
    assert f"  ×1: {skipped[4]}" in res.output  # each reason is its own kind here, shown whole
    st = cli.invoke(app, ["status", str(out)])
    assert line in st.output and "×1: " in st.output, st.output
    assert (
        json.loads(cli.invoke(app, ["status", str(out), "--json"]).output)["last_run"]["skipped_annotations"][
            "annotations"
        ]
        == 4
    )
    up = load_scene(root, "instances/2")  # the EXIF-rotated photo is lifted upright
    assert up["depth_mm"].shape == (64, 48)

    again = cli.invoke(app, ["run", str(f), "--no-progress"])
    assert again.exit_code == 0 and f"0 failed, {len(GOOD) + len(expected)} already done" in again.output
    assert "annotations skipped" not in again.output  # nothing lifted again
    # ...but the root's status still counts them: they lived under its last run alone, which now lifted
    # nothing (QA); the rate names the run it is of.
    st = cli.invoke(app, ["status", str(out)])
    assert line in st.output and "(latest run that lifted images: " in st.output, st.output
    assert json.loads(cli.invoke(app, ["status", str(out), "--json"]).output)["skipped_annotations"]["annotations"] == 4
    assert f"{len(expected)} of them failed before (--retry-failed re-runs them)" in again.output
    retry = cli.invoke(app, ["run", str(f), "--no-progress", "--retry-failed"])
    assert f"lifted 0 scene(s), {len(expected)} failed" in retry.output
    # Nothing lifted, but each image failed again for a reason of its own: a scheduled retry is no failed job.
    assert retry.exit_code == 0, retry.output
    assert f"the {len(expected)} retried image(s) failed again, each for a reason of its own" in retry.output
    assert all(n == 2 for k, n in CommitLog(root).load().attempts.items() if k in expected)


def test_a_manifest_with_broken_lines_lifts_the_others(ray_local, tmp_path):
    """A JSON Lines manifest whose lines 2 and 4 do not parse (one cut short, one a stray log line):
    the run warns at its start, lifts rows 1 and 3 and records the two with their line numbers."""
    (tmp_path / "a.jpg").write_bytes(_save(Image.fromarray(RGB), "JPEG"))
    (tmp_path / "b.jpg").write_bytes(_save(Image.fromarray(RGB[::-1].copy()), "JPEG"))
    lines = ['{"image": "a.jpg"}', '{"image": "c.jpg", "K": [[60, 0, 32],', '{"image": "b.jpg"}', "WARN disk slow"]
    (tmp_path / "frames.jsonl").write_text("\n".join(lines) + "\n")
    cfg = {
        "source": {"type": "manifest", "path": str(tmp_path / "frames.jsonl")},
        "stages": {
            "intrinsics": {"backend": "default_fov", "options": {"fov_deg": 60}},
            "metric_depth": {"backend": "crashtest", "options": {"depth_m": 2.5}, "resources": {"num_cpus": 0.5}},
            "gravity": {"backend": "input", "options": {"value": [0, 1, 0]}},
        },
        "output": str(tmp_path / "out"),
        "ray": {"stall_timeout_s": 120},
    }
    f = tmp_path / "run.yaml"
    f.write_text(yaml.safe_dump(cfg))
    res = CliRunner().invoke(app, ["run", str(f), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "2 of its 4 rows are not valid JSON (line 2, line 4); each fails as its own row" in res.output
    assert "lifted 2 scene(s), 2 failed" in res.output
    state = CommitLog(open_root(str(tmp_path / "out"))).load()
    assert state.done == {"frames/a.jpg", "frames/b.jpg"}
    assert state.failed["frames/#row1"].startswith("source: line 2 of the manifest is not valid JSON (")
    assert state.failed["frames/#row3"] == (
        "source: line 4 of the manifest is not valid JSON (Expecting value at column 1): 'WARN disk slow'"
    )
