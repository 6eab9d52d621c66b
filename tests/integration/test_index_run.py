"""A run over a `lift3d index` source: shards read by the workers, resume skips committed ids."""

import json

import cv2
import pytest
from typer.testing import CliRunner

from operators.geometry.synthetic import make_scene
from pipeline import runner
from pipeline.cli import app
from pipeline.commits import CommitLog
from pipeline.config import RunConfig
from pipeline.storage import open_root


def _coco(folder, n):
    (folder / "img").mkdir(parents=True)
    images, anns = [], []
    for i in range(n):
        s = make_scene(seed=i, width=96, height=72)
        cv2.imwrite(str(folder / "img" / f"{i}.png"), cv2.cvtColor(s.rgb, cv2.COLOR_RGB2BGR))
        images.append({"id": i + 1, "file_name": f"{i}.png", "width": 96, "height": 72})
        for a in s.coco_annotations(image_id=i + 1):
            anns.append(dict(a, id=len(anns) + 1))
    coco = {"images": images, "annotations": anns, "categories": make_scene(seed=0, width=96, height=72).categories}
    (folder / "instances.json").write_text(json.dumps(coco))


@pytest.mark.parametrize("metric", ["crashtest", "crashtest_task"])  # a model actor; tasks only (no reservations)
def test_index_then_run_and_resume(ray_local, tmp_path, metric):
    _coco(tmp_path, 10)
    res = CliRunner().invoke(
        app,
        ["index", str(tmp_path / "instances.json"), "--images", str(tmp_path / "img"), "--out", str(tmp_path / "idx"),
         "--shard-images", "4"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "indexed 10 images" in res.output and "into 3 shard(s)" in res.output
    if metric == "crashtest":
        raw_metric = {"backend": metric, "options": {"depth_m": 3.0}, "resources": {"num_cpus": 0.5}}
    else:
        raw_metric = {"backend": metric, "options": {"depth_m": 3.0}}
    raw = {
        "source": {"type": "index", "path": str(tmp_path / "idx")},
        "stages": {
            "intrinsics": {"backend": "default_fov"},
            "metric_depth": raw_metric,
            "gravity": {"backend": "input", "options": {"value": [0, 1, 0]}},
        },
        "output": str(tmp_path / "out"),
        "ray": {"rows_per_block": 3},
    }
    first = runner.run(RunConfig.model_validate(dict(raw, limit=4)), progress=False)
    assert (first.ok, first.failed, first.total) == (4, 0, 10), first.failures
    second = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (second.ok, second.skipped_done) == (6, 4)
    state = CommitLog(open_root(str(tmp_path / "out"))).load()
    assert state.done == {f"instances/{i}" for i in range(1, 11)}
    third = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (third.ok, third.skipped_done) == (0, 10)


def test_an_index_of_relative_paths_runs_from_its_folder(ray_local, tmp_path, monkeypatch):
    """An index built with a relative image root (as older `lift3d index` stored it; it now stores
    the root absolute) holds relative image paths: the workers, whose working directory is not the
    driver's, read them from the driver's."""
    from pipeline.coco_index import build_index

    _coco(tmp_path, 3)
    monkeypatch.chdir(tmp_path)
    build_index("instances.json", "img", "idx", shard_images=4)  # relative, as before
    raw = {
        "source": {"type": "index", "path": "idx"},
        "stages": {
            "intrinsics": {"backend": "default_fov"},
            "metric_depth": {"backend": "crashtest", "options": {"depth_m": 3.0}, "resources": {"num_cpus": 0.5}},
            "gravity": {"backend": "input", "options": {"value": [0, 1, 0]}},
        },
        "output": "out",
    }
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (3, 0), s.failures
    res = CliRunner().invoke(app, ["index", "instances.json", "--images", "img", "--out", "idx2"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "idx2" / "index.json").read_text())["images_root"] == str(tmp_path / "img")


def test_index_refuses_an_images_folder_that_is_not_there_before_reading_the_json(tmp_path, monkeypatch):
    # A run over that index would be refused at plan, after the whole JSON was indexed (minutes for
    # Objects365); a URL is left to the rows, as for a run.
    _coco(tmp_path, 2)
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["index", "instances.json", "--images", "imgs", "--out", "idx"])
    assert res.exit_code == 2 and "--images 'imgs' is not a folder" in res.output, res.output
    assert not (tmp_path / "idx").exists()
    res = CliRunner().invoke(app, ["index", "instances.json", "--images", "img", "--out", "idx"])
    assert res.exit_code == 0, res.output
