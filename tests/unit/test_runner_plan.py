"""The runner's driver and write-task functions, called directly (no Ray): run.json and index parts."""

import json

import numpy as np
import pytest

from pipeline import runner
from pipeline.commits import CommitLog, batch_key
from pipeline.config import ConfigError, RunConfig
from pipeline.demo import demo_config, write_demo_data
from pipeline.sources import SourceError
from pipeline.storage import open_root
from pipeline.writer import index_part_path, read_index, write_index_part

LIFT_KWARGS = {"categories": [], "fusion_method": None, "fusion_trim": 0.0, "filters": {}}


def _failed_batch(ids):
    return {
        "image_id": np.array(ids, dtype=object),
        "error": np.array([f"fetch: missing file {i}.png" for i in ids], dtype=object),
    }


def _index_row(image_id):
    return {"image_id": image_id, "scene_dir": f"scenes/{image_id}", "n_points": 1, "n_objects": 0, "bytes_written": 1}


def test_all_failed_batch_drops_the_part_of_a_killed_attempt(tmp_path):
    ids = ["d/a", "d/b"]
    root = open_root(str(tmp_path))
    key = batch_key(ids)
    # The killed attempt wrote its scenes and index part, but no marker.
    write_index_part(root, [_index_row(i) for i in ids], key)
    out = runner._lift_write(_failed_batch(ids), str(tmp_path), {}, LIFT_KWARGS, {})
    assert list(out["status"]) == ["failed", "failed"]
    assert CommitLog(root).committed_keys() == {key}
    assert not root.exists(index_part_path(key))
    assert read_index(root).num_rows == 0


def test_all_failed_retry_of_a_committed_task_keeps_its_part(tmp_path):
    # A Ray retry of a task whose marker exists does not change what that marker committed.
    ids = ["d/a", "d/b"]
    root = open_root(str(tmp_path))
    key = batch_key(ids)
    write_index_part(root, [_index_row(i) for i in ids], key)
    CommitLog(root).commit(key, [{"image_id": i, "status": "ok"} for i in ids])
    runner._lift_write(_failed_batch(ids), str(tmp_path), {}, LIFT_KWARGS, {})
    assert sorted(read_index(root)["image_id"].to_pylist()) == ids
    assert CommitLog(root).load().done == set(ids)


@pytest.fixture
def demo(tmp_path):
    write_demo_data(tmp_path / "data", n=2, width=96, height=72, visibility=False)
    return demo_config(tmp_path / "data", tmp_path / "out")


def test_failed_source_load_does_not_write_run_json(demo, tmp_path):
    bad = json.loads(json.dumps(demo))
    bad["source"]["path"] = str(tmp_path / "data" / "frames.jsnol")
    with pytest.raises(SourceError, match="frames.jsnol"):
        runner.plan_input(RunConfig.model_validate(bad), False, False)
    assert not (tmp_path / "out" / "run.json").exists()
    plan = runner.plan_input(RunConfig.model_validate(demo), False, False)
    assert plan.n_todo == 2
    run_json = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run_json["config"]["source"]["path"].endswith("frames.jsonl")
    # Once written, run.json still refuses another config (before anything is lifted).
    with pytest.raises(ConfigError, match="config hash"):
        runner.plan_input(RunConfig.model_validate(bad), False, False)


def _relative_demo(demo, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rel = json.loads(json.dumps(demo))
    rel["source"] = {"type": "manifest", "path": "data/frames.jsonl", "categories": "data/categories.json"}
    return rel


def test_root_started_with_relative_paths_continues_with_absolute_ones(demo, tmp_path, monkeypatch):
    # `lift3d run` with relative paths, then the same config through `lift3d submit` (absolute paths)
    rel = _relative_demo(demo, tmp_path, monkeypatch)
    runner.plan_input(RunConfig.model_validate(rel), False, False)
    assert runner.plan_input(RunConfig.model_validate(demo), False, False).n_todo == 2


def test_root_hashed_with_relative_paths_before_the_rule_still_continues(demo, tmp_path, monkeypatch):
    from pipeline.config import config_hash
    from pipeline.writer import write_run_json

    rel = RunConfig.model_validate(_relative_demo(demo, tmp_path, monkeypatch))
    old = config_hash(rel, paths_as_spelled=True)  # what such a root's run.json holds
    write_run_json(open_root(str(tmp_path / "out")), rel.model_dump(mode="json"), old, {})
    assert runner.plan_input(rel, False, False).n_todo == 2
    other = _relative_demo(demo, tmp_path, monkeypatch)
    other["fusion"] = {"method": "median_ratio"}
    with pytest.raises(ConfigError, match=f"config hash {old}"):
        runner.plan_input(RunConfig.model_validate(other), False, False)
