"""`lift3d report` on real runs over synthetic scenes whose object heights are known: the heights it
reports are the true ones, and a metric depth read 1.4× too far (a wrong depth_scale) shows as every
category coming out 1.4× too tall, flagged against the typical heights."""

import json
import shutil

import numpy as np
import pytest

from pipeline import runner
from pipeline.config import RunConfig
from pipeline.demo import demo_config, write_demo_data
from pipeline.report import format_report, report

SCALE_ERROR = 1.4


@pytest.fixture(scope="module")
def roots(ray_local, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    data = tmp / "data"
    write_demo_data(data, n=10, width=240, height=180, visibility=True)
    far = tmp / "far_data"  # its output root is tmp / "far"
    shutil.copytree(data, far)
    rows = [json.loads(x) for x in (far / "frames.jsonl").read_text().splitlines()]
    for r in rows:
        r["depth_scale"] = 1000 / SCALE_ERROR  # every depth read 1.4× too large
    (far / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = {}
    for name, folder in (("right", data), ("far", far)):
        s = runner.run(RunConfig.model_validate(demo_config(folder, tmp / name)), progress=False)
        assert (s.ok, s.failed) == (10, 0), s.failures
        out[name] = str(tmp / name)
    return out, json.loads((data / "truth.json").read_text())


def test_reported_heights_are_the_true_heights(roots):
    out, truth = roots
    rep = report(out["right"], progress=False)
    assert rep["scenes"]["scenes"] == 10 and rep["objects"]["read_scenes"] == 10
    true_cam = np.median([t["camera_height_m"] for t in truth.values()])
    assert rep["scenes"]["camera_height_m"]["p50"] == pytest.approx(true_cam, rel=0.01)
    assert rep["objects"]["cut off by the image border"] > 0
    # The true heights of the objects seen whole (not cut by the border, not hidden). The report's
    # median also counts partly hidden ones, which come out lower: a little under, never over.
    whole: dict[str, list[float]] = {}
    for t in truth.values():
        for o in t["objects"].values():
            if o["whole"]:
                whole.setdefault(o["category"], []).append(o["height_m"])
    checked = 0
    for row in rep["categories"]:
        if row["n"] >= 3 and len(whole.get(row["category"], [])) >= 2:
            true_median = float(np.median(whole[row["category"]]))
            assert 0.9 * true_median <= row["p50"] <= 1.02 * true_median, (row["category"], row["p50"], true_median)
            checked += 1
    assert checked >= 3
    flags = {r["category"]: r["flag"] for r in rep["categories"] if "flag" in r}
    assert "tall" not in flags.values() and "short" not in flags.values(), flags
    assert 0.9 < rep["height_ratio"]["median_ratio"] < 1.1


def test_a_scale_error_shows_in_every_category(roots):
    out, _ = roots
    right, far = report(out["right"], progress=False), report(out["far"], progress=False)
    by_cat = {r["category"]: r for r in right["categories"]}
    compared = 0
    for row in far["categories"]:
        base = by_cat[row["category"]]
        assert row["n"] == base["n"]  # the same objects are compared
        assert row["p50"] / base["p50"] == pytest.approx(SCALE_ERROR, rel=0.02), row["category"]
        compared += 1
    assert compared >= 4
    cam = far["scenes"]["camera_height_m"]["p50"] / right["scenes"]["camera_height_m"]["p50"]
    assert cam == pytest.approx(SCALE_ERROR, rel=0.01)
    ratio = far["height_ratio"]["median_ratio"] / right["height_ratio"]["median_ratio"]
    assert ratio == pytest.approx(SCALE_ERROR, rel=0.03)
    person = next(r for r in far["categories"] if r["category"] == "person")
    assert person["flag"] == "tall" and person["in_range"] < 0.2
    text = format_report(far)
    assert "person" in text and "tall" in text and f"{far['height_ratio']['median_ratio']:.2f}" in text
