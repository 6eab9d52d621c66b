"""`lift3d report` on roots written with the real writer and commit log: which objects are compared,
the sample, unreadable scenes, priors tables and the CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.report import PRIORS, HeightPrior, format_report, load_priors, report
from pipeline.writer import OBJECTS_FILE, scene_dir
from tests.unit.test_export import committed_root
from tests.unit.test_writer import make_scene

W, H = 32, 24


def person(height_m: float, bbox=(8, 4, 6, 14), n_inliers: int = 200, **extra) -> dict:
    return {"category": "person", "height_m": height_m, "bbox_xywh": list(bbox), "n_inliers": n_inliers, **extra}


def scene_with(image_id: str, objects: list[dict], camera_height_m: float = 1.5, seed: int = 0) -> dict:
    s = make_scene(image_id, n=50, seed=seed, h=H, w=W)
    s["objects"] = objects
    s["summary"] = {"width": W, "height": H, "camera_height_m": camera_height_m, "scale": 2.0}
    return s


def test_which_objects_are_compared(tmp_path):
    objs = [person(1.70 + 0.01 * k) for k in range(5)]
    objs += [
        person(0.9, bbox=(0, 4, 6, 14)),  # touches the left border: a lower bound
        person(1.2, bbox=(8, 10, 6, 14)),  # reaches the bottom edge (y + h = 24)
        person(1.75, n_inliers=5),  # too few points
        person(1.75, n_inliers=0, n_points=900),  # all its points trimmed as outliers
        person(None),  # no height
        person(1.6, reason="trimming runs did not overlap; used the percentile core"),
        {"category": "chair", "height_m": 0.9, "bbox_xywh": [10, 5, 5, 5], "n_points": 80},  # no n_inliers
        "not a record",
        person(1.7, bbox=(None, 4, 6, 14)),  # a box that is not four numbers
        person(1.7, bbox=(8, 4, "x", 14)),
    ]
    committed_root(tmp_path / "r", [scene_with("a/1", objs)])
    rep = report(str(tmp_path / "r"), progress=False)
    o = rep["objects"]
    assert (o["objects"], o["compared"], o["cut off by the image border"]) == (14, 6, 2)
    assert o["2D box unreadable"] == 2
    assert (o["fewer than 30 points"], o["no height"], o["not an object record"]) == (2, 1, 1)
    assert o["boxes with a reason (objects.json says it)"] == 1
    rows = {r["category"]: r for r in rep["categories"]}
    assert rows["person"]["n"] == 5 and rows["person"]["p50"] == pytest.approx(1.72)
    assert rows["person"]["ratio"] == pytest.approx(1.72 / PRIORS["person"].typical)
    assert rows["person"]["flag"] == "ok" and rows["person"]["in_range"] == 1.0
    assert rows["chair"]["flag"] == "few"  # 1 < min_objects: not in the overall ratio
    assert rep["height_ratio"] == {"median_ratio": pytest.approx(1.72 / 1.7), "categories": 1, "objects": 5}
    assert sum(rows["person"]["hist"]["counts"]) == 5
    text = format_report(rep)  # the count once, then the flag (the phrase was written out twice)
    assert text.count("cut off by the image border") == 1 and "(to compare those too: --include-cut-off)" in text
    # one category, a ratio above 1: worded for what they are (QA: "over 1 categories", "occlusion pulls it
    # below 1" of a ratio of 3.00)
    assert "over 1 category (5 objects): 1.01 (1 = the typical sizes; above 1: taller than typical" in text
    committed_root(tmp_path / "none", [scene_with("a/1", [])])
    text = format_report(report(str(tmp_path / "none"), progress=False))  # no rows: no table header over them
    assert "typical (range)" not in text and "no category has enough compared objects" in text
    with_cut = report(str(tmp_path / "r"), include_cut_off=True, progress=False)
    assert with_cut["objects"]["compared"] == 8
    assert "--include-cut-off" not in format_report(with_cut)
    assert {r["category"]: r["n"] for r in with_cut["categories"]}["person"] == 7


def test_sample_is_fixed_and_scene_figures_cover_every_scene(tmp_path):
    scenes = [scene_with(f"a/{k}", [person(1.7)], camera_height_m=1.0 + k / 100, seed=k) for k in range(30)]
    committed_root(tmp_path / "r", scenes)
    a = report(str(tmp_path / "r"), max_scenes=10, progress=False)
    b = report(str(tmp_path / "r"), max_scenes=10, progress=False)
    assert a["objects"]["sampled_scenes"] == a["objects"]["read_scenes"] == 10 and a == b
    assert a["objects"]["compared"] == 10
    assert a["scenes"]["scenes"] == 30 and a["scenes"]["camera_height_m"]["n"] == 30
    assert a["scenes"]["camera_height_m"]["p50"] == pytest.approx(np.median([1.0 + k / 100 for k in range(30)]))
    assert report(str(tmp_path / "r"), max_scenes=0, progress=False)["objects"]["read_scenes"] == 30
    assert "(sampled 10)" in format_report(a)


def test_an_unreadable_scene_is_counted_and_the_others_read(tmp_path):
    scenes = [scene_with(f"a/{k}", [person(1.7)], seed=k) for k in range(3)]
    root = committed_root(tmp_path / "r", scenes)
    root.write_bytes_atomic(f"{scene_dir('a/1')}/{OBJECTS_FILE}", b"{not json")
    (tmp_path / "r" / scene_dir("a/2") / OBJECTS_FILE).unlink()
    rep = report(str(tmp_path / "r"), progress=False)
    assert rep["objects"]["read_scenes"] == 1 and rep["objects"]["compared"] == 1
    assert rep["objects"]["unreadable_scenes"] == {
        f"{OBJECTS_FILE} is not JSON": 1,
        f"{OBJECTS_FILE} unreadable (FileNotFoundError)": 1,
    }


def test_priors_tables(tmp_path):
    (tmp_path / "p.yaml").write_text("person: [1.8, 1.9, 2.0]\nchair: {low: 0.4, typical: 0.45, high: 0.5}\n")
    (tmp_path / "p.json").write_text(json.dumps({"person": [1.8, 1.9, 2.0]}))
    table = load_priors(tmp_path / "p.yaml")
    assert table["person"] == HeightPrior(1.8, 1.9, 2.0) and table["chair"] == HeightPrior(0.4, 0.45, 0.5)
    assert load_priors(tmp_path / "p.json") == {"person": HeightPrior(1.8, 1.9, 2.0)}
    bads = {
        "[1, 2]": "maps category names",
        "cat: [0.3, 0.2, 0.4]": "low <= typical",
        "cat: [a, b, c]": "needs \\[low, typical, high\\]",
        "cat: [0, 0.2, 0.4]": "0 < low",
        "{bad": "bad.yaml: not valid JSON or YAML",  # yaml's ParserError ended `report` as a bug, exit 3 (QA)
    }
    for bad, message in bads.items():
        (tmp_path / "bad.yaml").write_text(bad)
        with pytest.raises(ValueError, match=message):
            load_priors(tmp_path / "bad.yaml")
    (tmp_path / "bad.yaml").write_bytes(b"cat: [\xff]")
    with pytest.raises(ValueError, match="bad.yaml: not a text"):
        load_priors(tmp_path / "bad.yaml")
    committed_root(tmp_path / "r", [scene_with("a/1", [person(1.7) for _ in range(5)])])
    rep = report(str(tmp_path / "r"), priors=table, progress=False)
    assert rep["categories"][0]["flag"] == "short" and rep["categories"][0]["in_range"] == 0.0


def test_cli(tmp_path):
    runner = CliRunner()
    assert "report" in runner.invoke(app, ["--help"]).output
    helped = runner.invoke(app, ["report", "--help"])
    assert helped.exit_code == 0 and "--max-scenes" in helped.output and "--priors" in helped.output
    committed_root(tmp_path / "r", [scene_with("a/1", [person(1.7) for _ in range(5)])])
    res = runner.invoke(app, ["report", str(tmp_path / "r"), "--json", str(tmp_path / "rep.json"), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "person" in res.output and "1.70 (1.00–1.95)" in res.output
    assert json.loads((tmp_path / "rep.json").read_text())["categories"][0]["n"] == 5
    # --priors adds to the built-in table (QA: it replaced it): chair stays compared, person is the file's.
    chairs = [{"category": "Chair", "height_m": 0.85, "bbox_xywh": [10, 5, 5, 5], "n_inliers": 99}] * 5
    committed_root(tmp_path / "r2", [scene_with("a/1", [person(1.7) for _ in range(5)] + chairs)])
    (tmp_path / "p.yaml").write_text("Person: [1.8, 1.9, 2.0]\n")
    args = ["report", str(tmp_path / "r2"), "--priors", str(tmp_path / "p.yaml"), "--json", str(tmp_path / "r2.json")]
    res = runner.invoke(app, [*args, "--no-progress"])
    assert res.exit_code == 0, res.output
    rows = {r["category"]: r for r in json.loads((tmp_path / "r2.json").read_text())["categories"]}
    assert rows["person"]["prior"]["typical"] == 1.9 and rows["person"]["flag"] == "short"
    assert rows["Chair"]["prior"]["typical"] == PRIORS["chair"].typical
    if os.access("/dev/full", os.W_OK) and os.access("/dev", os.W_OK):  # root: the path passes the check
        # A write that fails only at the end (a full disk) keeps the report in the temp folder and says so (QA).
        res = runner.invoke(app, ["report", str(tmp_path / "r"), "--json", "/dev/full", "--no-progress"])
        assert res.exit_code == 2 and "person" in res.output, res.output
        said = res.output.split("it is in ")[-1].strip()
        assert "--json /dev/full: the report could not be written there (OSError: No space left" in res.output
        assert json.loads(Path(said).read_text())["categories"][0]["n"] == 5
        Path(said).unlink()
    missing = runner.invoke(app, ["report", str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and "nothing: no such folder" in missing.output and "Traceback" not in missing.output
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["_commits", "index", "run.json", "scenes"]


def test_frustum_boxes_are_left_out_unless_asked_and_names_match_without_case(tmp_path):
    """Boxes-only datasets (Objects365: "Person", frustum boxes without points of their own). A
    frustum's height is an upper bound (on the ground-truth depth of SUN RGB-D frames a bed came
    out 4 m tall), so by default the report does not hold it against the typical heights."""
    objs = [
        {"category": "Person", "height_m": 1.7, "bbox_xywh": [8, 4, 6, 14], "n_points": 0, "box_method": "frustum"}
        for _ in range(5)
    ]
    committed_root(tmp_path / "r", [scene_with("a/1", objs)])
    rep = report(str(tmp_path / "r"), progress=False)
    assert rep["objects"]["compared"] == 0 and rep["objects"]["frustum boxes"] == 5 and not rep["categories"]
    assert "frustum boxes 5" in format_report(rep) and "--include-frustum" in format_report(rep)
    rep = report(str(tmp_path / "r"), progress=False, include_frustum=True)
    assert rep["objects"]["compared"] == 5 and rep["objects"]["box_methods"] == {"frustum": 5}
    row = rep["categories"][0]
    assert row["category"] == "Person" and row["prior"]["typical"] == 1.7 and row["flag"] == "ok"


def test_a_frustum_box_with_a_reason_is_a_frustum_box(tmp_path):
    """A box whose SAM mask came back empty falls back to its frustum, with the reason in objects.json:
    the report counted it under "no height", and --include-frustum left it out (QA)."""
    why = "the box_masks stage (hf:sam) returned an empty mask"
    obj = {"category": "person", "height_m": 1.7, "bbox_xywh": [8, 4, 6, 14], "n_points": 0, "box_method": "frustum"}
    committed_root(tmp_path / "r", [scene_with("a/1", [{**obj, "reason": why}, {**obj, "height_m": None}])])
    rep = report(str(tmp_path / "r"), progress=False)
    assert (rep["objects"]["frustum boxes"], rep["objects"]["no height"]) == (1, 1)
    rep = report(str(tmp_path / "r"), progress=False, include_frustum=True)
    assert rep["objects"]["compared"] == 1 and rep["objects"]["box_methods"] == {"frustum": 1}


def test_skipped_annotations_are_counted(tmp_path):
    """QA: a broken annotation (a 3-number bbox, an unknown category) leaves its image `ok`, the
    reason only in camera.json: nothing a user would see. The report counts them."""
    scenes = [scene_with(f"a/{k}", [person(1.7)], seed=k) for k in range(4)]
    for k, s in enumerate(scenes):
        s["summary"]["n_skipped_annotations"] = [0, 2, 0, 1][k]
    committed_root(tmp_path / "r", scenes)
    rep = report(str(tmp_path / "r"), progress=False)
    assert rep["scenes"]["skipped_annotations"] == {"annotations": 3, "scenes": 2}
    assert "  annotations skipped  3 in 2 scene(s): not lifted" in format_report(rep)
    clean = report(str(tmp_path / "r"), progress=False)
    clean["scenes"]["skipped_annotations"] = {"annotations": 0, "scenes": 0}
    assert "annotations skipped" not in format_report(clean)


def test_two_categories_of_one_name_are_two_rows(tmp_path):
    """QA: a Roboflow table numbers its supercategory and its one class alike ("object", ids 0 and 1);
    the report grouped by name and merged them into one row."""
    objs = [person(1.0 + 0.01 * k, category="object", category_id=k % 2) for k in range(6)]
    objs += [person(1.7, category_id=1)]  # a name of its own: shown as it is
    committed_root(tmp_path / "r", [scene_with("a/1", objs)])
    rep = report(str(tmp_path / "r"), progress=False)
    rows = {r["category"]: r for r in rep["categories"]}
    assert set(rows) == {"object (id 0)", "object (id 1)", "person"}
    assert (rows["object (id 0)"]["n"], rows["object (id 1)"]["n"]) == (3, 3)
    assert rows["object (id 1)"]["p50"] == pytest.approx(1.03) and rows["object (id 1)"]["category_id"] == 1
    assert "object (id 0)" in format_report(rep)
