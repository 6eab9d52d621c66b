"""The runner's driver and write-task functions, called directly (no Ray): run.json and index parts."""

import json
import time

import numpy as np
import pyarrow as pa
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
    # A killed attempt of another run (its tag) left a part too: its rows name no lifted image.
    write_index_part(root, [_index_row(i) for i in ids], key, "0badf00d")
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


def test_retry_of_a_committed_task_reports_the_commit_and_rewrites_nothing(tmp_path):
    # Ray re-runs a task whose worker died after its marker: a rerun that now fails (say, the
    # storage blinked) must neither replace the committed part nor disagree with the marker.
    ids = ["d/a", "d/b"]
    root = open_root(str(tmp_path))
    key = batch_key(ids)
    write_index_part(root, [_index_row("d/a")], key)
    CommitLog(root).commit(
        key, [{"image_id": "d/a", "status": "ok"}, {"image_id": "d/b", "status": "failed", "reason": "x"}]
    )
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    out = runner._lift_write(_failed_batch(ids), str(tmp_path), {}, LIFT_KWARGS, {})
    assert list(out["status"]) == ["ok", "failed"] and list(out["reason"]) == ["", "x"]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert read_index(root)["image_id"].to_pylist() == ["d/a"]


def test_a_batch_another_driver_commits_first_counts_as_done_elsewhere(tmp_path, monkeypatch):
    """Two drivers on one root lift the same batch; the other one's marker lands while this task
    is writing. Its commit stands, and this task reports the images as done elsewhere (it reported
    them as lifted by this run: both drivers said `lifted 12`, for 12 images in all)."""
    ids = ["d/a", "d/b"]
    root = open_root(str(tmp_path))
    other = [{"image_id": "d/a", "status": "ok"}, {"image_id": "d/b", "status": "failed", "reason": "theirs"}]
    real_commit = CommitLog.commit

    def lose_the_race(log, key, records, writer=None):
        if key == batch_key(ids):
            real_commit(log, key, other, writer="_runs/other.json")  # the other driver's, just before ours
        return real_commit(log, key, records, writer)

    monkeypatch.setattr(CommitLog, "commit", lose_the_race)
    out = runner._lift_write(_failed_batch(ids), str(tmp_path), {}, LIFT_KWARGS, {})
    assert list(out["elsewhere"]) == [True, True]
    assert list(out["status"]) == ["ok", "failed"] and list(out["reason"]) == ["", "theirs"]
    assert CommitLog(root).load().done == {"d/a"}
    plain = runner._lift_write(_failed_batch(["d/c"]), str(tmp_path), {}, LIFT_KWARGS, {})
    assert list(plain["elsewhere"]) == [False]


def test_a_marker_that_lands_while_the_task_lifts_keeps_the_other_driver_s_index_part(tmp_path, monkeypatch):
    """Two runs on one root at once: the other driver commits the batch (its part, then its marker)
    while this task lifts it. This task's index part overwrote the other's (an audit's two runs left
    3 committed scenes without an index row, export dropped them, splits refused the root); now the
    task looks for the marker again before its part and writes nothing."""
    ids = ["d/a", "d/b"]
    root = open_root(str(tmp_path))
    theirs = [{"image_id": "d/a", "status": "ok"}, {"image_id": "d/b", "status": "ok"}]

    def other_driver_commits(i):
        if i == 1:
            write_index_part(root, [{**_index_row(r["image_id"]), "n_points": 7} for r in theirs], batch_key(ids))
            CommitLog(root).commit(batch_key(ids), theirs, writer="_runs/other.json")

    batch = _lifting_batch(monkeypatch, ["d/a", "d/b"], other_driver_commits)
    monkeypatch.setattr(runner, "write_scene", lambda root, scene: _index_row(scene["image_id"]))
    out = runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {}, run_id="_runs/me.json")
    assert list(out["elsewhere"]) == [True, True] and list(out["status"]) == ["ok", "ok"]
    index = read_index(root)
    assert sorted(index["image_id"].to_pylist()) == ids and index["n_points"].to_pylist() == [7, 7]


@pytest.mark.parametrize(
    "mine,theirs",
    [
        (["ok", "ok"], ["ok", "failed"]),  # this task's part lists d/b, which the winning marker failed
        (["ok", "failed"], ["ok", "ok"]),  # the other's d/b row must survive this task's part
        (["failed", "failed"], ["ok", "failed"]),  # this task has no part (all failed): the other's stays
    ],
)
def test_a_marker_that_lands_between_the_part_and_the_commit_leaves_an_index_that_matches_it(
    tmp_path, monkeypatch, mine, theirs
):
    """The other driver wrote its part and then its marker after this task's last look, while this task
    wrote its own part: one part was overwritten by the other (the loser wrote last, the winner's rows
    were gone, or an all-failed loser removed the winner's part). Parts now carry their run's tag, and
    read_index keeps the rows of images a marker lists as lifted: the index is exactly the committed
    scenes, whichever run lifted them."""
    from pipeline.writer import writer_tag

    ids = ["d/a", "d/b"]
    root = open_root(str(tmp_path))
    names = [i + ("!" if st == "failed" else "") for i, st in zip(ids, mine, strict=True)]
    batch = _lifting_batch(monkeypatch, names)
    batch["image_id"] = np.array(ids, dtype=object)
    real_commit = CommitLog.commit
    other = [
        {"image_id": i, "status": st, "reason": "theirs" if st == "failed" else None}
        for i, st in zip(ids, theirs, strict=True)
    ]
    their_rows = [{**_index_row(r["image_id"]), "n_points": 7} for r in other if r["status"] == "ok"]

    def lose_the_race(log, key, records, writer=None):
        write_index_part(root, their_rows, key, writer_tag("_runs/other.json"))  # before our part: see below
        real_commit(log, key, other, writer="_runs/other.json")
        return real_commit(log, key, records, writer)

    def scenes(self, b):  # rows named as `names` say (failed ends in '!'), ids as `ids`
        for i, name in enumerate(names):
            if name.endswith("!"):
                yield i, None, "lift: no valid depth"
            else:
                yield i, {"image_id": ids[i], "camera": {}, "summary": {}, "coord": np.zeros((4, 3), np.float32)}, ""

    from operators.stages.lift import LiftStage

    monkeypatch.setattr(LiftStage, "scenes", scenes)
    monkeypatch.setattr(runner, "write_scene", lambda root, scene: _index_row(scene["image_id"]))
    monkeypatch.setattr(CommitLog, "commit", lose_the_race)
    out = runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {}, run_id="_runs/me.json")
    assert list(out["elsewhere"]) == [True, True] and list(out["status"]) == theirs
    done = CommitLog(root).load().done
    index = read_index(root)
    assert set(index["image_id"].to_pylist()) == done  # every committed scene, no failed image
    from pipeline.writer import compact_index

    compact_index(root, min_files=1)  # the same after compaction
    assert set(read_index(root)["image_id"].to_pylist()) == done


def test_a_marker_found_at_the_start_of_a_task_is_told_by_its_writer(tmp_path):
    """The usual two-driver case: the other run committed the batch before this run's task began.
    The marker's writer tells it from this run's own earlier attempt (a Ray retry), whose commit
    still counts as lifted by this run; a marker of unknown writer (older versions) too."""
    root = open_root(str(tmp_path))
    log = CommitLog(root)
    for ids, writer, mine, elsewhere in (
        (["d/a"], "_runs/other.json", "_runs/me.json", True),
        (["d/b"], "_runs/me.json", "_runs/me.json", False),
        (["d/c"], None, "_runs/me.json", False),
    ):
        log.commit(batch_key(ids), [{"image_id": ids[0], "status": "ok"}], writer=writer)
        out = runner._lift_write(_failed_batch(ids), str(tmp_path), {}, LIFT_KWARGS, {}, run_id=mine)
        assert list(out["status"]) == ["ok"] and list(out["elsewhere"]) == [elsewhere], ids
    assert log.writer_of(log.marker_path(batch_key(["d/a"]))) == "_runs/other.json"
    assert log.load().done == {"d/a", "d/b", "d/c"}


def test_a_run_warns_of_other_runs_without_an_end(tmp_path):
    import os
    import platform

    now = 10_000.0
    mine = {"started_at": now, "pid": os.getpid(), "host": platform.node()}
    dead = subprocess_pid_that_exited()
    here = platform.node()
    runs = [
        {"started_at": now - 100, "pid": 12, "host": "other-node"},  # elsewhere, recent: listed
        {"started_at": now - 9000, "pid": 12, "host": "other-node", "alive_at": now - 30},  # heartbeat: listed
        {"started_at": now - 9000, "pid": 12, "host": "other-node", "alive_at": now - 900},  # stale: killed
        {"started_at": now - 90, "pid": dead, "host": here},  # here and gone: killed, not listed
        {"started_at": now - 80, "pid": os.getppid(), "host": here, "ended_at": now - 20},  # ended
        {"started_at": now - 70, "pid": os.getppid(), "host": here},  # here and alive
        mine,
    ]
    assert [r["started_at"] for r in runner.other_live_runs(runs, mine, now)] == [now - 100, now - 9000, now - 70]


def test_the_journal_beats_while_a_run_lasts(tmp_path, monkeypatch):
    from pipeline.writer import write_run_json

    root = open_root(str(tmp_path))
    write_run_json(root, {"source": {"type": "folder", "path": "imgs"}}, "h", {})  # a run's root has it
    clock = [1000.0]
    monkeypatch.setattr(runner.time, "time", lambda: clock[0])
    j = runner.RunJournal.start(root, "h", 5, False, False, 1000.0)
    j.beat()  # within HEARTBEAT_S of the start: nothing written
    assert "alive_at" not in json.loads((tmp_path / j.path).read_text())
    clock[0] += runner.HEARTBEAT_S + 1
    j.beat()
    j._beating.join(10)  # written in a thread of its own
    assert json.loads((tmp_path / j.path).read_text())["alive_at"] == clock[0]


def subprocess_pid_that_exited() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture
def demo(tmp_path):
    write_demo_data(tmp_path / "data", n=2, width=96, height=72, visibility=False)
    return demo_config(tmp_path / "data", tmp_path / "out")


def test_the_root_keeps_the_category_table_and_refuses_another(demo, tmp_path):
    runner.plan_input(RunConfig.model_validate(demo), False, False)
    cats = json.loads((tmp_path / "data" / "categories.json").read_text())["categories"]
    stored = json.loads((tmp_path / "out" / "categories.json").read_text())["categories"]
    assert [(c["segment"], c["id"], c["name"]) for c in stored] == [(k, c["id"], c["name"]) for k, c in enumerate(cats)]
    runner.plan_input(RunConfig.model_validate(demo), False, False)  # the same table continues
    # The categories file edited in place: the config hash cannot see it, the stored table does.
    swapped = [cats[1], cats[0], *cats[2:]]
    (tmp_path / "data" / "categories.json").write_text(json.dumps({"categories": swapped}))
    with pytest.raises(ConfigError, match=f"segment 0 is {cats[0]['id']}:'{cats[0]['name']}' there"):
        runner.plan_input(RunConfig.model_validate(demo), False, False)
    runner.plan_input(RunConfig.model_validate(demo), False, True)  # --force-config takes the new one
    stored = json.loads((tmp_path / "out" / "categories.json").read_text())["categories"]
    assert [c["id"] for c in stored] == [c["id"] for c in swapped]


def test_status_of_the_config_notes_a_category_table_that_run_would_refuse(demo, tmp_path):
    """`status --help` promises a note when `lift3d run` of the config would refuse the root; an edited
    categories file (the same path: the hash cannot see it) got none (QA)."""
    from typer.testing import CliRunner

    from pipeline.cli import app

    cfg = RunConfig.model_validate(demo)
    runner.plan_input(cfg, False, False)
    root = open_root(str(tmp_path / "out"))
    CommitLog(root).commit(batch_key(["x"]), [{"image_id": "x", "status": "ok"}])
    assert "config_mismatch" not in runner.status(str(tmp_path / "out"), cfg=cfg)
    cats = json.loads((tmp_path / "data" / "categories.json").read_text())["categories"]
    renamed = [{**cats[0], "name": "renamed"}, *cats[1:]]
    (tmp_path / "data" / "categories.json").write_text(json.dumps({"categories": renamed}))
    note = runner.status(str(tmp_path / "out"), cfg=cfg)["config_mismatch"]
    assert f"segment 0 is {cats[0]['id']}:'{cats[0]['name']}' there, {cats[0]['id']}:'renamed' now" in note
    with pytest.raises(ConfigError, match="the source's category table changed"):  # as run says
        runner.plan_input(cfg, False, False)
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps(demo))
    res = CliRunner().invoke(app, ["status", str(config)])
    assert res.exit_code == 0 and "would refuse it" in res.output and "'renamed' now" in res.output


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


def test_root_hashed_with_a_relative_model_path_before_the_rule_still_continues(demo, tmp_path, monkeypatch):
    from pipeline.config import config_hash
    from pipeline.writer import write_run_json

    rel = _relative_demo(demo, tmp_path, monkeypatch)
    (tmp_path / "weights" / "m").mkdir(parents=True)
    rel["stages"]["metric_depth"]["model"] = "weights/m"  # a local folder, spelled relative
    cfg = RunConfig.model_validate(rel)
    old = config_hash(cfg, models_as_spelled=True)  # what such a root's run.json holds
    assert old != config_hash(cfg)
    write_run_json(open_root(str(tmp_path / "out")), cfg.model_dump(mode="json"), old, {})
    assert runner.plan_input(cfg, False, False).n_todo == 2


def _no_categories(cfg: dict, tmp_path, annotations: bool) -> dict:
    """The demo config with its manifest's category table dropped (and, if asked, its annotations)."""
    out = json.loads(json.dumps(cfg))
    out["source"].pop("categories")
    if not annotations:
        man = tmp_path / "data" / "frames.jsonl"
        rows = [json.loads(line) for line in man.read_text().splitlines()]
        for n, row in enumerate(rows):
            row["annotations"] = ["", "[ ]", None][n % 3]
        man.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return out


def test_annotations_without_a_category_table_are_refused(demo, tmp_path):
    # Without categories every point would silently get segment -1: refuse before anything runs.
    cfg = RunConfig.model_validate(_no_categories(demo, tmp_path, annotations=True))
    with pytest.raises(SourceError, match=r"2 row\(s\) carry annotations .*set `source.categories`"):
        runner.plan_input(cfg, False, False)
    assert not (tmp_path / "out" / "run.json").exists()


def test_a_source_without_annotations_needs_no_category_table(demo, tmp_path):
    cfg = RunConfig.model_validate(_no_categories(demo, tmp_path, annotations=False))
    assert runner.plan_input(cfg, False, False).n_todo == 2


def _coco(tmp_path, annotations: list, categories: list) -> str:
    (tmp_path / "imgs").mkdir(exist_ok=True)
    images = [{"id": 1, "file_name": "a.png", "width": 8, "height": 8}, {"id": 2, "file_name": "b.png"}]
    coco = {"images": images, "annotations": annotations, "categories": categories}
    path = tmp_path / "coco.json"
    path.write_text(json.dumps(coco))
    return str(path)


ANN = {"id": 7, "image_id": 1, "category_id": 1, "bbox": [1, 1, 4, 4], "area": 16, "iscrowd": 0}


@pytest.mark.parametrize("via_index", [False, True])
@pytest.mark.parametrize(
    "annotations, categories, refused",
    [([ANN], [], True), ([ANN], [{"id": 1, "name": "box"}], False), ([], [], False)],
)
def test_coco_and_index_sources_with_annotations_need_categories(tmp_path, annotations, categories, refused, via_index):
    from pipeline.coco_index import build_index

    coco = _coco(tmp_path, annotations, categories)
    if via_index:
        build_index(coco, str(tmp_path / "imgs"), str(tmp_path / "idx"), progress=False)
        source = {"type": "index", "path": str(tmp_path / "idx")}
    else:
        source = {"type": "coco", "annotations": coco, "images": str(tmp_path / "imgs")}
    cfg = RunConfig.model_validate({**demo_config(tmp_path, tmp_path / "out"), "source": source})
    if refused:
        with pytest.raises(SourceError, match="no category table.*`categories`"):
            runner.plan_input(cfg, False, False)
        assert not (tmp_path / "out" / "run.json").exists()
    else:
        assert runner.plan_input(cfg, False, False).n_todo == 2


def _log_table(commits: list[tuple[float, int]]) -> pa.Table:
    """Commit-log rows: per (seconds since the epoch, images) one commit listing that many ok ids."""
    ms = [int(t * 1000) for t, n in commits for _ in range(n)]
    return pa.table(
        {
            "image_id": [f"i{k}" for k in range(len(ms))],
            "status": ["ok"] * len(ms),
            "committed_at": pa.array(ms, pa.timestamp("ms", tz="UTC")),
        }
    )


def test_status_rate_is_that_of_the_latest_run():
    day0 = 1.7e9
    first = [(day0 + k, 10) for k in range(10)]  # 10 img/s for 9 s
    resumed = [(day0 + 3 * 86400 + 2 * k, 10) for k in range(6)]  # 5 img/s, three days later
    rate, window = runner._latest_rate(_log_table(first + resumed))
    assert rate == 5.0 and window == {"images": 50, "seconds": 10.0}  # the first commit opens the window
    assert runner._latest_rate(_log_table(first))[0] == 10.0
    assert runner._latest_rate(_log_table([(day0, 10)])) is None  # one commit: no span to divide by


def test_status_counts_an_index_from_index_json_and_a_coco_json_streaming(tmp_path, monkeypatch):
    from pipeline import coco_index
    from pipeline.config import CocoSource, IndexSource
    from pipeline.sources import coco_rows

    coco = {
        "images": [{"id": k, "file_name": f"{k}.jpg"} for k in range(7)] + [{"file_name": "no-id.jpg"}, 3, {"id": 2}],
        "annotations": [{"image_id": 1, "bbox": [0, 0, 1, 1], "category_id": 1}],
        "categories": [{"id": 1, "name": "person"}],
    }
    path = tmp_path / "c.json"
    path.write_text(json.dumps(coco))
    want = coco_rows(CocoSource(annotations=str(path), images="/img")).table.num_rows
    assert want == 8  # dicts with an id, the repeated id 2 included (its row fails)
    assert runner._source_total(CocoSource(annotations=str(path), images="/img"), None) == want
    coco_index.build_index(str(path), "/img", str(tmp_path / "idx"), progress=False)

    def no_shard_reads(*a, **k):
        raise AssertionError("status read every shard to count the rows")

    monkeypatch.setattr(coco_index, "index_rows", no_shard_reads)
    assert runner._source_total(IndexSource(path=str(tmp_path / "idx")), None) == want
    with pytest.raises(SourceError, match="not valid JSON"):
        (tmp_path / "bad.json").write_text('{"images": [{"id": 1}, ')
        runner._source_total(CocoSource(annotations=str(tmp_path / "bad.json"), images="/img"), None)


def _journal(root, config_hash: str, t0: float, end: tuple | None) -> None:
    j = runner.RunJournal.start(root, config_hash, todo=10, retry_failed=False, forced=False, t0=t0)
    if end is not None:
        j.end(*end)


def test_a_root_whose_runs_all_ended_before_any_commit_takes_another_config(demo, tmp_path):
    """A start that failed (say a model that would not load), or a run that failed every image, leaves
    run.json but no scene: the next config may take the root over. One still running (no end
    journaled) or with a lifted image may not."""
    from pipeline.config import config_hash

    other = json.loads(json.dumps(demo))
    other["fusion"] = {"method": "median_ratio"}
    first, second = RunConfig.model_validate(demo), RunConfig.model_validate(other)
    runner.plan_input(first, False, False)
    root = open_root(str(tmp_path / "out"))
    _journal(root, config_hash(first), time.time(), None)  # started, no end, its process alive: running
    with pytest.raises(ConfigError, match="config hash") as refused:
        runner.plan_input(second, False, False)
    # ...naming what differs, and nothing else (paths, the dataset name and batching are the same; QA)
    assert 'what differs from the root\'s run.json:\n    fusion.method: "mean_ratio" → "median_ratio"\nUse' in str(
        refused.value
    )
    for rel in root.list("_runs"):
        root.remove_many([rel])
    _journal(root, config_hash(first), 1000.0, ("error", 0, 0, 3.0))
    assert runner.plan_input(second, False, False).n_todo == 2
    assert json.loads((tmp_path / "out" / "run.json").read_text())["config_hash"] == config_hash(second)
    CommitLog(root).commit(batch_key(["x"]), [{"image_id": "x", "status": "failed", "reason": "r"}])
    with pytest.raises(ConfigError, match="config hash"):  # its start has not journaled: its claim stands
        runner.plan_input(first, False, False)
    # Every run of it ended and it recorded failures only (QA: a column typo failed every image): no
    # scene of it exists, so the first config takes the root back, and those failures go with it
    _journal(root, config_hash(second), 2000.0, ("finished", 0, 1, 3.0))
    plan = runner.plan_input(first, False, False)
    assert plan.notes[0] == (
        f"note: {tmp_path / 'out'}: its config (hash {config_hash(second)}) lifted no image and recorded 1 "
        "failure(s); this config takes the root over and those records are cleared"
    )
    assert CommitLog(root).load().n_markers == 0 and plan.n_todo == 2
    assert json.loads((tmp_path / "out" / "run.json").read_text())["config_hash"] == config_hash(first)
    CommitLog(root).commit(batch_key(["y"]), [{"image_id": "y", "status": "ok"}])
    _journal(root, config_hash(first), 3000.0, ("finished", 1, 0, 3.0))
    with pytest.raises(ConfigError, match="config hash"):  # a scene: the root is the first config's
        runner.plan_input(second, False, False)


def test_a_root_whose_only_run_was_killed_before_any_commit_takes_another_config(demo, tmp_path):
    """QA: a run killed outright (SIGKILL, the OOM killer) before its first commit journals no end,
    so the root refused every other config for good (--force-config then listed both configs in
    status, though the first made nothing). Its process gone, nothing of it can be running."""
    import subprocess
    import sys

    from pipeline.config import config_hash

    other = json.loads(json.dumps(demo))
    other["fusion"] = {"method": "median_ratio"}
    first, second = RunConfig.model_validate(demo), RunConfig.model_validate(other)
    runner.plan_input(first, False, False)
    root = open_root(str(tmp_path / "out"))
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    j = runner.RunJournal.start(root, config_hash(first), todo=2, retry_failed=False, forced=False, t0=time.time())
    j.doc["pid"] = int(gone.stdout)  # the killed run's process: exited
    j._write()
    assert runner.plan_input(second, False, False).n_todo == 2  # taken over, no --force-config
    _journal(root, config_hash(second), time.time(), ("finished", 2, 0, 5.0))
    st = runner.status(str(tmp_path / "out"))
    assert st["config_hash"] == config_hash(second) and "config_hashes" not in st
    # On another host a run is judged by its heartbeat: a fresh one keeps its claim.
    fresh = json.loads(json.dumps(other))
    fresh["fusion"] = {"method": "least_squares"}
    j = runner.RunJournal.start(root, config_hash(second), todo=2, retry_failed=False, forced=False, t0=time.time())
    j.doc.update(host="another-node", pid=1)
    j._write()
    for rel in root.list("_commits"):
        root.remove_many([rel])
    with pytest.raises(ConfigError, match="config hash"):
        runner.plan_input(RunConfig.model_validate(fresh), False, False)


def test_hash_mismatch_names_a_source_path_that_does_not_exist(demo, tmp_path):
    runner.plan_input(RunConfig.model_validate(demo), False, False)
    CommitLog(open_root(str(tmp_path / "out"))).commit(batch_key(["x"]), [{"image_id": "x", "status": "ok"}])
    typo = json.loads(json.dumps(demo))
    typo["source"]["path"] = str(tmp_path / "data" / "frames.jsnol")
    with pytest.raises(ConfigError, match="frames.jsnol' does not exist — a typo"):
        runner.plan_input(RunConfig.model_validate(typo), False, False)


def test_status_reads_the_journal_groups_reasons_and_lists_failures(demo, tmp_path):
    from typer.testing import CliRunner

    from pipeline.cli import app

    runner.plan_input(RunConfig.model_validate(demo), False, False)
    root = open_root(str(tmp_path / "out"))
    h = json.loads((tmp_path / "out" / "run.json").read_text())["config_hash"]
    _journal(root, h, 1000.0, ("interrupted", 3, 0, 30.0))
    _journal(root, "feedfacefeedface", 5000.0, ("finished", 8, 3, 4.0))  # --force-config with another one
    failed = [
        {"image_id": f"d/{k}", "status": "failed", "reason": f"fetch: missing file /data/img_{k}.jpg"} for k in range(3)
    ] + [
        {"image_id": "d/z", "status": "failed", "reason": "decode: cannot identify image file <_io.BytesIO object>"},
        {"image_id": "d/a\tb\nc.jpg", "status": "failed", "reason": "lift: C:\\x\n"},
        {"image_id": "d/r\x1b[31med", "status": "failed", "reason": "lift: odd \x1b[31mred\tx"},
    ]
    CommitLog(root).commit(batch_key(["d/0"]), failed + [{"image_id": "d/ok", "status": "ok"}])
    st = runner.status(str(tmp_path / "out"))
    assert st["last_run"]["outcome"] == "finished" and st["runs"] == 2
    assert st["images_per_s"] == 2.0 and st["rate_window"] == {"images": 8, "seconds": 4.0}
    assert st["config_hashes"] == {h: 1, "feedfacefeedface": 1}
    assert st["failed_by_kind"]["fetch: missing file …"]["n"] == 3
    res = CliRunner().invoke(app, ["status", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "×3  fetch: missing file …" in res.output and "×1  decode: cannot identify" in res.output
    # a reason's control characters are written out: one line stays one, and no escape code reaches a terminal
    assert "×1  lift: odd \\x1b[31mred\\tx" in res.output and "\x1b" not in res.output
    assert "last run  started" in res.output and ": finished, 8 lifted, 3 failed" in res.output
    assert "written with more than one config" in res.output
    listed = CliRunner().invoke(app, ["status", str(tmp_path / "out"), "--failed"])
    lines = listed.output.splitlines()
    assert lines[0] == "d/0\tfetch: missing file /data/img_0.jpg" and len(lines) == 6
    # one line and two fields per image, whatever its name holds (escaped as \t, \n, \\)
    assert all(len(line.split("\t")) == 2 for line in lines)
    assert "d/a\\tb\\nc.jpg\tlift: C:\\\\x\\n" in lines
    assert "d/r\\x1b[31med\tlift: odd \\x1b[31mred\\tx" in lines


def test_a_kind_whose_reasons_are_all_alike_is_shown_whole():
    kinds = runner.reason_kinds(
        ["metric_depth: 'depth' is missing for this image"] * 3 + ["fetch: missing file /a", "fetch: missing file /b"]
    )
    assert kinds["metric_depth: '…' is missing for this image"] == {
        "n": 3,
        "example": "metric_depth: 'depth' is missing for this image",
        "same": True,
    }
    assert kinds["fetch: missing file …"]["same"] is False


def test_failure_reasons_drop_object_addresses():
    r = "decode: not a decodable image (cannot identify image file <_io.BytesIO object at 0x7f9e657a4860>)"
    assert runner.clean_reason(r) == r.replace(" at 0x7f9e657a4860>", ">")
    assert runner.clean_reason("") == "" and runner.clean_reason(None) is None
    assert runner.reason_kind("decode: image is 9500x10000 = 95000000 pixels, over the limit of 100") == (
        "decode: image is NxN = N pixels, over the limit of N"
    )
    assert runner.reason_kind("lift: no floor/ground plane found") == "lift: no floor/ground plane found"
    # a sign is part of its number (QA: "non-finite scale -N" read like data); a hyphen between words is not
    assert runner.reason_kind("fusion: scale -3.5 (got [-0.5, 2]) on 2024-12-01, x-1, K[0]-1") == (
        "fusion: scale N (got [N, N]) on N-N-N, x-N, K[N]-N"
    )
    # a quoted token without a letter or digit is the reason's own word, not a value (QA: it read '…')
    assert runner.reason_kind("source: file_name '../../x' escapes the image root (absolute or '..')") == (
        "source: file_name '…' escapes the image root (absolute or '..')"
    )
    assert runner.reason_kind("image_id '' is empty; got 'abc' and '-', column \"depth\"") == (
        "image_id '' is empty; got '…' and '-', column '…'"  # each quote pairs with its own (review)
    )
    # a newline in a file name split the path in two kinds, "×6 fetch: missing file …" and "×1 …/n\nl.png" (QA)
    assert runner.reason_kind("fetch: missing file /data/n\nl.png") == runner.reason_kind("fetch: missing file /d/a")


def test_a_stage_column_no_manifest_row_has_is_refused_before_anything_runs(tmp_path):
    """`column: KK` (a typo) failed every image one by one, and the root then needed --force-config
    --retry-failed (QA). A column no row has is refused at the plan, naming the rows' columns; one
    that some rows have is left to the rows."""
    rows = [{"image": f"{k}.png", "depth": f"{k}.png", "depth_scale": 1000, "K": [500, 500, 2, 2]} for k in range(3)]
    rows[1]["g_cam"] = [0, 1, 0]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

    def plan(out="out", **stages):
        base = {
            "intrinsics": {"backend": "input", "column": "K"},
            "metric_depth": {"backend": "input", "column": "depth"},
        }
        cfg = {"source": {"type": "manifest", "path": str(tmp_path / "m.jsonl")}, "stages": base | stages}
        return runner.plan_input(RunConfig.model_validate(cfg | {"output": str(tmp_path / out)}), False, False)

    with pytest.raises(SourceError, match=r"stages.intrinsics.column 'KK': none of the 3 rows .* has it \(their "
                       r"columns: K, depth, depth_scale, g_cam, image\); did you mean 'K'\?"):  # fmt: skip
        plan(intrinsics={"backend": "input", "column": "KK"})
    with pytest.raises(SourceError, match="stages.metric_depth.column 'depth_m'"):
        plan(metric_depth={"backend": "fake", "column": "depth_m"})
    with pytest.raises(SourceError, match="stages.intrinsics.column 'fx'"):  # a key nested in a value is none (QA)
        rows[0]["calib"] = {"fx": 500}
        (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        plan(intrinsics={"backend": "input", "column": "fx"})
    del rows[0]["calib"]
    assert not (tmp_path / "out").exists()
    (tmp_path / "m.jsonl").write_text("".join(json.dumps({"image": f"{k}.png"}) + "\n" for k in range(2)))
    with pytest.raises(
        SourceError, match=r"stages.intrinsics.column 'K': none of the 2 rows .* \(their columns: image\)$"
    ):
        plan()  # rows with no other column: nothing to read at all
    (tmp_path / "m.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert plan("a", gravity={"backend": "input", "column": "g_cam"}).table.num_rows == 3  # one row has it
    assert plan("b", intrinsics={"backend": "input", "options": {"value": [500, 500, 2, 2]}}).table.num_rows == 3


def test_a_source_that_cannot_give_one_image_is_refused_before_anything_runs(tmp_path):
    def plan(source: dict):
        stages = {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "fake"}}
        cfg = {"source": source, "stages": stages, "output": str(tmp_path / "out")}
        return runner.plan_input(RunConfig.model_validate(cfg), False, False)

    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no pictures here")
    with pytest.raises(SourceError, match="no images found"):
        plan({"type": "folder", "path": str(tmp_path / "empty")})
    with pytest.raises(SourceError, match=r"no images found \(files ending \.jpg, _rgb\.png\)"):  # as matched
        plan({"type": "folder", "path": str(tmp_path / "empty"), "extensions": ["JPG", "_rgb.png"]})
    for name in ("old/run.json", "old/scenes/ab/x/depth.png"):  # only another run's outputs: say so (QA)
        (tmp_path / "empty" / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "empty" / name).write_text('{"config_hash": "0123"}')
    with pytest.raises(
        SourceError, match=r"no images left to lift\n  source.path .* holds lift3d output root\(s\) \(old\)"
    ):
        plan({"type": "folder", "path": str(tmp_path / "empty")})
    gt = tmp_path / "gt.jsonl"  # rows with other columns but no `image`: not a lift3d manifest
    gt.write_text("".join(json.dumps({"rgb": f"{k}.png", "depth": f"{k}.png"}) + "\n" for k in range(3)))
    with pytest.raises(SourceError, match="none of its 3 rows has an `image`"):
        plan({"type": "manifest", "path": str(gt)})
    (tmp_path / "empty.jsonl").write_text("\n")  # no rows: refused like an empty folder (it exited 0)
    with pytest.raises(SourceError, match="the manifest has no rows"):
        plan({"type": "manifest", "path": str(tmp_path / "empty.jsonl")})
    coco = tmp_path / "c.json"
    coco.write_text(json.dumps({"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [], "categories": []}))
    with pytest.raises(SourceError, match="source.images .*nowhere' is not a folder"):
        plan({"type": "coco", "annotations": str(coco), "images": str(tmp_path / "nowhere")})
    (tmp_path / "imgs").mkdir()
    no_images = tmp_path / "none.json"  # an images list of nothing usable: it ran, lifting nothing, exit 0
    no_images.write_text(json.dumps({"images": [{"file_name": "a.jpg"}], "annotations": [], "categories": []}))
    why = r"the COCO JSON lists no usable `images`\n.*1 without an `id` \(images\[0\]\)"
    with pytest.raises(SourceError, match=why):
        plan({"type": "coco", "annotations": str(no_images), "images": str(tmp_path / "imgs")})
    assert not (tmp_path / "out" / "run.json").exists()  # none of them claimed the root
    assert plan({"type": "coco", "annotations": str(coco), "images": str(tmp_path / "imgs")}).n_todo == 1


def test_a_start_that_has_not_journaled_yet_keeps_its_claim(demo, tmp_path):
    """Config Z failed to start (ended, no commit); X writes run.json and is about to journal its
    start when Y arrives: Y must be refused, not take the root over from X."""
    from pipeline.config import config_hash

    z, x, y = (json.loads(json.dumps(demo)) for _ in range(3))
    x["fusion"], y["fusion"] = {"method": "median_ratio"}, {"method": "least_squares"}
    z_cfg, x_cfg, y_cfg = (RunConfig.model_validate(c) for c in (z, x, y))
    root = open_root(str(tmp_path / "out"))
    runner.plan_input(z_cfg, False, False)
    _journal(root, config_hash(z_cfg), 1000.0, ("error", 0, 0, 3.0))
    runner.plan_input(x_cfg, False, False)  # takes over from Z; its journal entry comes next
    with pytest.raises(ConfigError, match="config hash"):
        runner.plan_input(y_cfg, False, False)
    # Status names only configs that may have written scenes: Z's failed start wrote none.
    _journal(root, config_hash(x_cfg), 2000.0, ("finished", 2, 0, 5.0))
    assert "config_hashes" not in runner.status(str(tmp_path / "out"))


def test_status_of_an_older_root_and_of_non_strict_json(demo, tmp_path):
    runner.plan_input(RunConfig.model_validate(demo), False, False)
    run_json = json.loads((tmp_path / "out" / "run.json").read_text())
    run_json["config"]["stages"]["metric_depth"]["options"]["foo"] = 1  # what an older lift3d accepted
    (tmp_path / "out" / "run.json").write_text(json.dumps(run_json))
    st = runner.status(str(tmp_path / "out"))
    assert st["total"] == 2 and st["remaining"] == 2
    coco = tmp_path / "nan.json"
    coco.write_text('{"images": [{"id": 1, "file_name": "a.jpg"}, {"id": 2, "file_name": "b.jpg"}], '
                    '"annotations": [{"image_id": 1, "area": NaN}], "categories": []}')  # fmt: skip
    from pipeline.config import CocoSource

    assert runner._source_total(CocoSource(annotations=str(coco), images=str(tmp_path)), None) == 2


def test_skipped_failures_count_only_images_of_this_source(demo, tmp_path):
    cfg = RunConfig.model_validate(demo)
    runner.plan_input(cfg, False, False)
    ids = [json.loads(x)["image_id"] for x in (tmp_path / "data" / "frames.jsonl").read_text().splitlines()]
    records = [{"image_id": ids[0], "status": "failed", "reason": "r"}]
    records += [{"image_id": f"gone/{k}", "status": "failed", "reason": "r"} for k in range(3)]
    CommitLog(open_root(str(tmp_path / "out"))).commit(batch_key(["f"]), records)
    plan = runner.plan_input(cfg, False, False)
    assert plan.summary.skipped_failed == 1 and "1 of them failed before" in plan.summary.line()


def test_url_image_roots_are_left_to_the_rows():
    runner.check_images_root("source.images", "http://127.0.0.1:9/no/listing", None)  # no request made
    with pytest.raises(SourceError, match="is not a folder"):
        runner.check_images_root("source.images", "/lift3d/no/such/folder", None)


@pytest.mark.parametrize(
    "age_s, shown", [(30, "running (alive 30 s ago)"), (3600, "ended while the store was away; last seen")]
)
def test_status_tells_a_running_run_from_a_killed_one(demo, tmp_path, age_s, shown):
    import time

    from typer.testing import CliRunner

    from pipeline.cli import app

    runner.plan_input(RunConfig.model_validate(demo), False, False)
    root = open_root(str(tmp_path / "out"))
    j = runner.RunJournal.start(root, "h", 10, False, False, time.time() - 7200)
    j.doc["alive_at"] = time.time() - age_s
    j._write()
    res = CliRunner().invoke(app, ["status", str(tmp_path / "out")])
    assert res.exit_code == 0 and shown in res.output, res.output


def test_status_calls_a_run_whose_process_is_gone_killed_at_once(demo, tmp_path):
    """A run killed on this host: its heartbeat is recent, but its pid is gone (QA: 'running (alive
    50 s ago)' for up to 10 minutes after a kill -9)."""
    import subprocess
    import time

    from typer.testing import CliRunner

    from pipeline.cli import app

    runner.plan_input(RunConfig.model_validate(demo), False, False)
    root = open_root(str(tmp_path / "out"))
    dead = subprocess.Popen(["true"])
    dead.wait()
    j = runner.RunJournal.start(root, "h", 10, False, False, time.time() - 60)
    j.doc["alive_at"], j.doc["pid"] = time.time() - 20, dead.pid
    j._write()
    res = CliRunner().invoke(app, ["status", str(tmp_path / "out")])
    assert res.exit_code == 0 and f"(its process, pid {dead.pid} on this host, is gone)" in res.output
    assert "running" not in res.output


@pytest.mark.parametrize("spelled, dataset", [(".", "data"), ("./", "data"), ("imgs", "imgs"), ("../imgs", "imgs")])
def test_image_ids_keep_the_dataset_name_of_the_path_as_written(tmp_path, monkeypatch, spelled, dataset):
    """Local paths reach the workers absolute, but a folder source's default dataset name stays that
    of its path as written: `.` names ids `data/...` as it always did (its absolute path would name
    them after the working folder, and a resumed root would lift every image again)."""
    from PIL import Image

    (tmp_path / "imgs").mkdir()
    Image.new("RGB", (8, 8)).save(tmp_path / "imgs" / "a.png")
    monkeypatch.chdir(tmp_path / "imgs" if spelled.startswith(".") and spelled != "../imgs" else tmp_path)
    if spelled == "../imgs":
        (tmp_path / "sub").mkdir()
        monkeypatch.chdir(tmp_path / "sub")
    raw = {
        "source": {"type": "folder", "path": spelled},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "crashtest"}},
        "output": str(tmp_path / "out"),
    }
    plan = runner.plan_input(RunConfig.model_validate(raw), False, False)
    assert plan.table["image_id"].to_pylist() == [f"{dataset}/a.png"]
    assert plan.table["uri"].to_pylist() == [str(tmp_path / "imgs" / "a.png")]


@pytest.mark.parametrize("first, then", [(".", "abs"), ("abs", ".")])
def test_a_root_keeps_its_dataset_name_whichever_way_the_path_is_spelled(tmp_path, monkeypatch, first, then):
    """`lift3d submit` sends the cluster the folder `.` as its absolute path, which hashes alike but
    named the ids after the folder (`imgs/...`) where `lift3d run` names them `data/...`: a root
    started one way and continued the other lifted every image again. The root's recorded name wins."""
    from PIL import Image

    (tmp_path / "imgs").mkdir()
    Image.new("RGB", (8, 8)).save(tmp_path / "imgs" / "a.png")
    monkeypatch.chdir(tmp_path / "imgs")
    spell = {".": ".", "abs": str(tmp_path / "imgs")}
    names = {".": "data", "abs": "imgs"}

    def plan(path):
        raw = {
            "source": {"type": "folder", "path": path},
            "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "crashtest"}},
            "output": str(tmp_path / "out"),
        }
        return runner.plan_input(RunConfig.model_validate(raw), False, False)

    assert plan(spell[first]).table["image_id"].to_pylist() == [f"{names[first]}/a.png"]
    assert plan(spell[then]).table["image_id"].to_pylist() == [f"{names[first]}/a.png"]
    # A root of its own still takes the name of its path as written.
    monkeypatch.chdir(tmp_path)
    raw = {
        "source": {"type": "folder", "path": str(tmp_path / "imgs")},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "crashtest"}},
        "output": str(tmp_path / "out2"),
    }
    assert runner.plan_input(RunConfig.model_validate(raw), False, False).table["image_id"].to_pylist() == [
        "imgs/a.png"
    ]


def test_root_hashed_before_path_options_were_absolute_still_continues(demo, tmp_path, monkeypatch):
    """Until path-valued options were hashed absolute, a root's hash had its model path absolute and
    its `hub_dir` as written; such a root continues (the review found it refused)."""
    import pipeline.config as config_mod

    monkeypatch.chdir(tmp_path)
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "m.pth").write_bytes(b"x")
    (tmp_path / "clones" / "Metric3D").mkdir(parents=True)
    raw = json.loads(json.dumps(demo))
    raw["stages"]["metric_depth"] = {
        "backend": "crashtest",
        "model": "./ckpt/m.pth",
        "options": {"depth_m_env": "X"},
    }
    # crashtest reads no hub_dir: put one on a backend that does, as the old code hashed it
    raw["stages"]["intrinsics"] = {"backend": "wildcamera", "options": {"hub_dir": "clones/Metric3D"}}
    cfg = RunConfig.model_validate(raw)

    def old_rule(stage, options=True):  # the rule before 2ce7c5a: the model only
        if stage.get("model"):
            stage["model"] = config_mod.model_path(stage["model"])
        return stage

    with monkeypatch.context() as m:
        m.setattr(config_mod, "absolute_stage_paths", old_rule)
        m.setattr(runner, "with_absolute_paths", lambda c: c)
        runner.plan_input(cfg, False, False)
        old_hash = json.loads((tmp_path / "out" / "run.json").read_text())["config_hash"]
    assert old_hash != config_mod.config_hash(cfg)
    runner.plan_input(cfg, False, False)  # continues, no ConfigError


def test_no_compaction_while_another_run_lives(tmp_path, monkeypatch):
    """A run that ends folds the markers into one file, unless another run of the root is alive:
    that run's tasks look for their batch's own marker, and would lift a compacted batch again."""
    import os
    import platform
    import time

    root = open_root(str(tmp_path))
    log = CommitLog(root)
    monkeypatch.setattr(runner, "COMPACT_AT", 3)
    for k in range(4):
        log.commit(batch_key([f"d/{k}"]), [{"image_id": f"d/{k}", "status": "ok"}])
    mine = runner.RunJournal.start(root, "h", 1, False, False, time.time()).doc
    other = runner.RunJournal.start(root, "h", 1, False, False, time.time() - 5)
    other.doc["pid"] = os.getppid()  # alive, on this host
    other.doc["host"] = platform.node()
    other._write()
    assert not runner.compact_if_alone(root, mine) and len(log.marker_files()) == 4
    other.end("finished", 1, 0, 5.0)
    assert runner.compact_if_alone(root, mine) and [p.split("/")[-1][:10] for p in log.marker_files()] == ["compacted-"]
    assert log.load().done == {f"d/{k}" for k in range(4)}


def test_a_root_that_kept_credentials_is_scrubbed_at_its_next_start(demo, tmp_path):
    """Roots started before credentials were kept out of run.json: the next start rewrites it
    without them, keeping everything else (the hash, the endpoint)."""
    runner.plan_input(RunConfig.model_validate(demo), False, False)
    path = tmp_path / "out" / "run.json"
    doc = json.loads(path.read_text())
    doc["config"]["storage_options"] = {
        "key": "AKIA",
        "secret": "s3cr3t",
        "client_kwargs": {"endpoint_url": "http://x"},
    }
    path.write_text(json.dumps(doc))
    runner.plan_input(RunConfig.model_validate(demo), False, False)
    after = json.loads(path.read_text())
    assert after["config"]["storage_options"] == {"client_kwargs": {"endpoint_url": "http://x"}}
    assert after["config_hash"] == doc["config_hash"] and after["created_at"] == doc["created_at"]
    assert "s3cr3t" not in path.read_text()


def test_status_failed_into_a_closed_pipe_is_quiet(tmp_path):
    """`lift3d status ROOT --failed | head -1` printed a BrokenPipeError traceback and exited 1."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "out").mkdir()
    root = open_root(str(tmp_path / "out"))
    (tmp_path / "out" / "run.json").write_text(json.dumps({"config_hash": "h", "config": {}}))
    ids = [f"d/{k:05d}" for k in range(20000)]
    CommitLog(root).commit(batch_key(ids), [{"image_id": i, "status": "failed", "reason": "x"} for i in ids])
    repo = Path(runner.__file__).resolve().parents[1]
    cmd = f"set -o pipefail; {sys.executable} -m pipeline status {tmp_path / 'out'} --failed | head -1"
    res = subprocess.run(
        ["bash", "-c", cmd], capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(repo))
    )
    assert res.returncode == 0 and res.stdout == "d/00000\tx\n", (res.returncode, res.stderr[-1000:])
    assert "BrokenPipeError" not in res.stderr
    # Any command, any size of output: `true` reads nothing and is gone before status writes (QA:
    # `lift3d status ROOT | head -4` printed the traceback too).
    for args in ("", "--json"):
        cmd = f"set -o pipefail; {sys.executable} -m pipeline status {tmp_path / 'out'} {args} | true"
        res = subprocess.run(
            ["bash", "-c", cmd], capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(repo))
        )
        assert res.returncode == 0 and "BrokenPipeError" not in res.stderr, (args, res.stderr[-1000:])


def test_status_lists_the_outputs_revisions_a_root_holds(demo, tmp_path):
    """Scenes of one config hash may differ across lift3d versions that changed how a scene is
    made (writer.OUTPUTS_REV): the journal records each run's revision, and status lists them."""
    from typer.testing import CliRunner

    from pipeline.cli import app
    from pipeline.writer import OUTPUTS_REV

    runner.plan_input(RunConfig.model_validate(demo), False, False)
    root = open_root(str(tmp_path / "out"))
    old = runner.RunJournal.start(root, "h", 10, False, False, 1000.0)
    del old.doc["outputs_rev"]  # a run journaled by an older lift3d
    old.end("finished", 4, 0, 5.0)
    new = runner.RunJournal.start(root, "h", 6, False, False, 2000.0)
    assert new.doc["outputs_rev"] == OUTPUTS_REV
    new.end("finished", 6, 0, 5.0)
    st = runner.status(str(tmp_path / "out"))
    assert st["outputs_revs"] == {1: 1, OUTPUTS_REV: 1}
    res = CliRunner().invoke(app, ["status", str(tmp_path / "out")])
    assert "scenes of more than one outputs revision" in res.output


def test_a_sigterm_in_ray_s_start_is_an_interruption_and_a_stall_is_journaled_as_one(demo, tmp_path, monkeypatch):
    """ray.init sets a SIGTERM handler of its own, before lift3d's, that calls sys.exit(15): a
    scheduler's SIGTERM then ended the run with exit 15, no message and an 'error' in the journal."""
    import signal

    def sigterm_in_ray_init(cfg, address=None):
        raise SystemExit(signal.SIGTERM)  # what ray.init's handler raises where the signal lands

    monkeypatch.setattr(runner, "init_ray", sigterm_in_ray_init)
    with pytest.raises(runner.Interrupted):
        runner.run(RunConfig.model_validate(demo), progress=False)
    root = open_root(str(tmp_path / "out"))
    assert [r["outcome"] for r in runner.read_journal(root)] == ["interrupted"]

    def stall(*_a, **_k):
        raise runner.StallError("no image finished in 1s")

    monkeypatch.setattr(runner, "init_ray", lambda cfg, address=None: None)
    monkeypatch.setattr(runner, "check_resources", lambda cfg: None)
    monkeypatch.setattr(runner, "build_dataset", stall)
    with pytest.raises(runner.StallError):
        runner.run(RunConfig.model_validate(demo), progress=False)
    assert [r["outcome"] for r in runner.read_journal(root)][-1] == "stalled"
    monkeypatch.setattr(runner, "init_ray", lambda cfg, address=None: (_ for _ in ()).throw(SystemExit(3)))
    with pytest.raises(SystemExit):  # any other exit is not ours to reinterpret
        runner.run(RunConfig.model_validate(demo), progress=False)


def test_a_run_tells_what_the_source_could_not_use(tmp_path):
    """COCO `images` entries without an `id` or that are no object, and annotations whose image_id
    matches no image, were left out with no word from `lift3d run` (`lift3d index` counted the
    orphans). The run warns of them, also when nothing is left to do."""
    (tmp_path / "imgs").mkdir()
    images = [{"id": 1, "file_name": "a.jpg"}, {"file_name": "b.jpg"}, "c.jpg"]
    coco = {"images": images, "annotations": [{"id": 1, "image_id": 7, "bbox": [0, 0, 1, 1]}], "categories": []}
    (tmp_path / "c.json").write_text(json.dumps(coco))
    cfg = RunConfig.model_validate(
        {
            "source": {"type": "coco", "annotations": str(tmp_path / "c.json"), "images": str(tmp_path / "imgs")},
            "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "crashtest"}},
            "output": str(tmp_path / "out"),
        }
    )
    plan = runner.plan_input(cfg, False, False)
    assert plan.n_todo == 1 and len(plan.notes) == 2
    CommitLog(open_root(str(tmp_path / "out"))).commit(batch_key(["c/1"]), [{"image_id": "c/1", "status": "ok"}])
    told: list[str] = []
    summary = runner.run(cfg, warn=told.append)  # nothing to do: no Ray starts
    assert summary.total == 1 and told == plan.notes
    assert "2 of its 3 `images` entries give no image: 1 without an `id` (images[1]); 1 not an object" in told[0]
    assert "1 annotation(s) name an image_id that no image has (the first: annotations[0], image_id 7)" in told[1]

    # The same JSON through `lift3d index`: it says so when it builds, and a run of the index at its start
    # (QA: an index source never gave the notes the README promises).
    from typer.testing import CliRunner

    from pipeline.cli import app

    coco["annotations"].append("not an annotation")
    (tmp_path / "c.json").write_text(json.dumps(coco))
    res = CliRunner().invoke(
        app, ["index", str(tmp_path / "c.json"), "--images", str(tmp_path / "imgs"), "--out", str(tmp_path / "idx")]
    )
    assert res.exit_code == 0, res.output
    assert (
        "2 of its 3 `images` entries give no image: 1 without an `id` (images[1]); 1 not an object (images[2])"
        in res.output
    )
    assert "1 annotation(s) name an image_id that no image has" in res.output
    assert "1 `annotations` entries are not objects and are not used" in res.output
    raw = json.loads(json.dumps(cfg.model_dump(mode="json")))
    raw["source"] = {"type": "index", "path": str(tmp_path / "idx")}
    raw["output"] = str(tmp_path / "out_idx")
    plan = runner.plan_input(RunConfig.model_validate(raw), False, False)
    assert len(plan.notes) == 3 and all(
        n.startswith(f"note: source.path ({tmp_path / 'idx'}), from its COCO JSON:") for n in plan.notes
    )
    assert "1 without an `id` (images[1]); 1 not an object (images[2])" in plan.notes[0]


def test_a_folder_source_s_output_root_inside_it_is_not_lifted(tmp_path):
    (tmp_path / "imgs" / "out" / "scenes" / "x").mkdir(parents=True)
    (tmp_path / "imgs" / "a.jpg").write_bytes(b"img")
    (tmp_path / "imgs" / "out" / "scenes" / "x" / "depth.png").write_bytes(b"scene")
    cfg = {
        "source": {"type": "folder", "path": str(tmp_path / "imgs")},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "fake"}},
        "output": str(tmp_path / "imgs" / "out"),
    }
    plan = runner.plan_input(RunConfig.model_validate(cfg), False, False)
    assert plan.table["image_id"].to_pylist() == ["imgs/a.jpg"] and "lies inside source.path" in plan.notes[0]
    assert runner.status(str(tmp_path / "imgs" / "out"))["total"] == 1


def test_error_line_names_the_exception_inside_a_ray_task_error():
    """A run ended by a Ray task's error: its first lines name Ray's wrappers, so `lift3d status` would
    have said 'RayTaskError(UserCodeException): ray::MapBatches...'; the task's own exception is wanted."""
    from ray.exceptions import RayTaskError

    tb = (
        'Traceback (most recent call last):\n  File "runner.py", line 1, in _lift_write\n'
        'botocore.exceptions.EndpointConnectionError: Could not connect to the endpoint URL: "http://x/b"'
    )
    e = RayTaskError("MapBatches(_run_steps)", tb, ValueError("lost in pickling"))
    assert runner.error_line(e) == (
        'botocore.exceptions.EndpointConnectionError: Could not connect to the endpoint URL: "http://x/b"'
    )
    assert runner.error_line(OSError(28, "No space left on device")) == "OSError: [Errno 28] No space left on device"


def _lifting_batch(monkeypatch, ids, before_lift=lambda i: None):
    """_lift_write over `ids` whose lift yields a stand-in scene each (None, with an error, for ids
    ending in '!'); before_lift(i) runs just before row i is lifted."""
    from operators.stages.lift import LiftStage

    def scenes(self, batch):
        for i, image_id in enumerate(batch["image_id"]):
            before_lift(i)
            if str(image_id).endswith("!"):
                yield i, None, "lift: no valid depth"
            else:
                scene = {"image_id": str(image_id), "camera": {}, "summary": {}, "coord": np.zeros((4, 3), np.float32)}
                yield i, scene, ""

    monkeypatch.setattr(LiftStage, "scenes", scenes)
    return {"image_id": np.array(ids, dtype=object), "error": np.array([""] * len(ids), dtype=object)}


@pytest.mark.parametrize("where", ["scene", "marker"])
def test_a_full_output_root_stops_the_task_and_records_nothing(tmp_path, monkeypatch, where):
    """A full disk is not the images' fault. Its ENOSPC on a scene was recorded as the image's failure
    ('write: unexpected OSError: [Errno 28] ...'): a 30-image run on a full disk exited 0 with 23 failed,
    and a rerun after freeing space skipped them (--retry-failed needed). Now the task raises OutputFull
    and writes no marker, so a plain rerun lifts the batch; on the marker's own write, the same error."""
    import errno

    ids = ["d/a", "d/b"]
    batch = _lifting_batch(monkeypatch, ids)
    full = OSError(errno.ENOSPC, "No space left on device")

    def no_space(*_a, **_k):
        raise full

    if where == "scene":
        monkeypatch.setattr(runner, "write_scene", no_space)
    else:
        monkeypatch.setattr(runner, "write_scene", lambda root, scene: _index_row(scene["image_id"]))
        monkeypatch.setattr(CommitLog, "commit", no_space)
    with pytest.raises(runner.OutputFull) as info:
        runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {})
    assert info.value.errno == errno.ENOSPC and f"the output root {tmp_path} is full" in str(info.value)
    state = CommitLog(open_root(str(tmp_path))).load()
    assert state.n_markers == 0 and not state.done and not state.failed


def test_a_scene_write_error_other_than_a_full_disk_is_still_the_image_s_failure(tmp_path, monkeypatch):
    import errno

    batch = _lifting_batch(monkeypatch, ["d/a", "d/b"])

    def broken(root, scene):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(runner, "write_scene", broken)
    out = runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {})
    assert list(out["status"]) == ["failed", "failed"]
    assert out["reason"][0] == "write: unexpected OSError: [Errno 5] Input/output error"


def test_a_scene_is_written_while_the_next_image_is_lifted(tmp_path, monkeypatch):
    """The fsync'd writes (~10 ms a 640×480 scene here) overlap the next lift: the write of row 0 waits
    until row 1's lift has begun, which only a write in the background lets happen (else: timeout)."""
    import threading

    lifting = [threading.Event() for _ in range(3)]
    overlapped = []

    def write(root, scene):
        i = int(scene["image_id"][-1])
        if i + 1 < len(lifting):
            overlapped.append(lifting[i + 1].wait(timeout=20))
        return _index_row(scene["image_id"])

    batch = _lifting_batch(monkeypatch, ["d/0", "d/1", "d/2"], lambda i: lifting[i].set())
    monkeypatch.setattr(runner, "write_scene", write)
    out = runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {})
    assert overlapped == [True, True]
    assert list(out["status"]) == ["ok", "ok", "ok"]
    assert sorted(read_index(open_root(str(tmp_path)))["image_id"].to_pylist()) == ["d/0", "d/1", "d/2"]


def test_a_scene_above_the_write_behind_limit_is_written_before_the_next_lift(tmp_path, monkeypatch):
    """A task never holds two large scenes (16 MP: ~560 MB each): above WRITE_BEHIND_MAX_BYTES the
    write finishes before the next image is lifted."""
    written, seen_at_lift = [], []
    batch = _lifting_batch(monkeypatch, ["d/0", "d/1"], lambda i: seen_at_lift.append(list(written)))
    monkeypatch.setattr(runner, "write_scene", lambda root, scene: written.append(scene["image_id"]) or {})
    monkeypatch.setattr(runner, "WRITE_BEHIND_MAX_BYTES", 47)  # the stand-in scenes hold 48 bytes
    monkeypatch.setattr(runner, "write_index_part", lambda *a: None)
    runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {})
    assert seen_at_lift == [[], ["d/0"]]


def test_write_behind_keeps_each_image_s_record_in_order_with_lift_and_write_failures(tmp_path, monkeypatch):
    import errno

    ids = ["d/0", "d/1!", "d/2", "d/3!", "d/4"]
    batch = _lifting_batch(monkeypatch, ids)

    def write(root, scene):
        if scene["image_id"] == "d/2":
            raise OSError(errno.EIO, "Input/output error")
        return _index_row(scene["image_id"])

    monkeypatch.setattr(runner, "write_scene", write)
    out = runner._lift_write(batch, str(tmp_path), {}, LIFT_KWARGS, {})
    assert list(out["image_id"]) == ids
    assert list(out["status"]) == ["ok", "failed", "failed", "failed", "ok"]
    assert list(out["reason"]) == [
        "",
        "lift: no valid depth",
        "write: unexpected OSError: [Errno 5] Input/output error",
        "lift: no valid depth",
        "",
    ]
    state = CommitLog(open_root(str(tmp_path))).load()
    assert sorted(state.done) == ["d/0", "d/4"] and sorted(state.failed) == ["d/1!", "d/2", "d/3!"]
    assert sorted(read_index(open_root(str(tmp_path)))["image_id"].to_pylist()) == ["d/0", "d/4"]


def test_status_counts_what_the_source_holds_now(demo, tmp_path):
    """QA: remaining was total − done − failed, so a folder that lost 3 images and gained 2 after a
    finished run read "done 10, remaining 0". It is now the source's ids not yet done or failed, and
    the root's ids the source no longer holds are counted apart."""
    runner.plan_input(RunConfig.model_validate(demo), False, False)
    root = open_root(str(tmp_path / "out"))
    ids = [json.loads(line)["image_id"] for line in (tmp_path / "data" / "frames.jsonl").read_text().splitlines()]
    recs = [{"image_id": ids[0], "status": "ok"}, {"image_id": "demo/gone_1", "status": "ok"}]
    recs.append({"image_id": "demo/gone_2", "status": "failed", "reason": "fetch: missing file /x"})
    CommitLog(root).commit(batch_key([r["image_id"] for r in recs]), recs)
    st = runner.status(str(tmp_path / "out"))
    assert (st["total"], st["done"], st["failed"], st["remaining"], st["not_in_source"]) == (2, 2, 1, 1, 2)


def test_a_rerun_with_nothing_to_do_is_the_last_run_status_shows(demo, tmp_path):
    """QA: a rerun that found everything done journaled nothing, so status kept naming the kill
    before it as the last run. Its rate stays the last lifting run's."""
    from pipeline.config import config_hash

    cfg = RunConfig.model_validate(demo)
    runner.plan_input(cfg, False, False)
    root = open_root(str(tmp_path / "out"))
    ids = [json.loads(line)["image_id"] for line in (tmp_path / "data" / "frames.jsonl").read_text().splitlines()]
    _journal(root, config_hash(cfg), time.time() - 100, ("interrupted", 2, 0, 50.0))
    CommitLog(root).commit(batch_key(ids), [{"image_id": i, "status": "ok"} for i in ids])
    summary = runner.run(cfg, progress=False)  # nothing to do: no Ray starts
    assert summary.ok == 0 and summary.skipped_done == 2
    st = runner.status(str(tmp_path / "out"))
    assert st["runs"] == 2 and st["last_run"]["outcome"] == "finished" and st["last_run"]["ok"] == 0
    assert st["images_per_s"] == pytest.approx(2 / 50.0)  # the interrupted run's, not the no-op's


def test_a_cluster_address_nothing_listens_at_fails_at_once_and_writes_nothing(tmp_path):
    """`--address 127.0.0.1:1` hung in ray.init for minutes, Ray's GCS warnings every ~40 s, after the
    root's run.json was made (QA). A TCP probe before the plan fails it in one line."""
    import socket

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there now
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConnectionError, match=rf"cannot reach a Ray cluster at 127.0.0.1:{port}: 127.0.0.1:{port} "
                       "connection refused. Give the head's GCS address"):  # fmt: skip
        runner.check_cluster_reachable(f"127.0.0.1:{port}")
    with pytest.raises(ConnectionError, match="'x' is no port number"):
        runner.check_cluster_reachable("127.0.0.1:x")
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port} connection refused"):  # a trailing / is no part
        runner.check_cluster_reachable(f"ray://127.0.0.1:{port}/")
    with socket.socket() as s:  # something listens: the probe passes (ray.init then judges it)
        s.bind(("127.0.0.1", 0))
        s.listen()
        runner.check_cluster_reachable(f"127.0.0.1:{s.getsockname()[1]}")
        runner.check_cluster_reachable(f"ray://127.0.0.1:{s.getsockname()[1]}")
    runner.check_cluster_reachable("auto")  # Ray's to resolve
    (tmp_path / "m.jsonl").write_text(json.dumps({"image": "a.png", "depth": "a.png", "K": [9, 9, 2, 2]}) + "\n")
    cfg = RunConfig.model_validate(
        {
            "source": {"type": "manifest", "path": str(tmp_path / "m.jsonl")},
            "stages": {"intrinsics": {"backend": "input"}, "metric_depth": {"backend": "input", "column": "depth"}},
            "output": str(tmp_path / "out"),
        }
    )
    with pytest.raises(ConnectionError, match="cannot reach a Ray cluster"):
        runner.run(cfg, address=f"127.0.0.1:{port}", progress=False)
    assert not (tmp_path / "out").exists()


def test_the_summary_says_when_limit_left_images_for_a_later_run(demo):
    """`limit: 1` of 2 images: the summary read "lifted 1 ..., 0 already done (of 2 in the source)",
    nothing saying why the rest was not lifted (QA)."""
    plan = runner.plan_input(RunConfig.model_validate({**demo, "limit": 1}), False, False)
    assert plan.n_todo == 1 and plan.summary.left_by_limit == 1
    assert plan.summary.line().endswith("\n1 more to lift: `limit` stopped this run (rerun without it)")
    plan = runner.plan_input(RunConfig.model_validate({**demo, "limit": 5}), False, False)
    assert plan.summary.left_by_limit == 0 and "limit" not in plan.summary.line()


def test_an_output_folder_with_files_of_its_own_is_refused(demo, tmp_path):
    """`output: .` (or ~) wrote scenes, _commits/ and run.json among the user's files without a word
    (QA). A folder with files of its own and no run.json is refused; hidden files and a root's own
    entries are fine."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / ".DS_Store").write_text("")
    with pytest.raises(ConfigError, match=r"output .*out is a folder with files of its own \(notes.txt\) and no "
                       r"lift3d run \(no run.json\)"):  # fmt: skip
        runner.plan_input(RunConfig.model_validate(demo), False, False)
    assert sorted(p.name for p in out.iterdir()) == [".DS_Store", "notes.txt"]
    (out / "notes.txt").unlink()
    (out / "_commits").mkdir()  # a root's own (its run.json lost): continued
    assert runner.plan_input(RunConfig.model_validate(demo), False, False).n_todo == 2


def test_an_output_inside_another_root_is_refused(demo, tmp_path):
    """A root made in another's scenes/ was accepted (QA): its run.json, _commits/ and scenes lay among
    the outer root's scenes."""
    outer = tmp_path / "out"
    assert runner.plan_input(RunConfig.model_validate(demo), False, False).n_todo == 2
    assert (outer / "run.json").is_file()
    for inner in (outer / "scenes" / "x", outer / "a" / "b"):
        demo["output"] = str(inner)
        with pytest.raises(ConfigError, match=rf"output {inner} lies inside the output root {outer} \(it has"):
            runner.plan_input(RunConfig.model_validate(demo), False, False)
        assert not inner.exists()
    demo["output"] = str(tmp_path / "out2" / "x")  # beside it: fine
    assert runner.plan_input(RunConfig.model_validate(demo), False, False).n_todo == 2
    (tmp_path / "tool").mkdir()
    (tmp_path / "tool" / "run.json").write_text('{"name": "another tool\'s"}')  # no lift3d root above
    demo["output"] = str(tmp_path / "tool" / "lifted")
    assert runner.plan_input(RunConfig.model_validate(demo), False, False).n_todo == 2


def test_an_s3_output_prefix_with_objects_of_its_own_is_refused(demo, s3_endpoint):
    """The same on S3, from one page of the prefix's listing: a prefix holding a user's objects got
    scenes/, _commits/ and run.json among them (QA). Another prefix of the same bucket is no concern."""
    import uuid

    from tests.conftest import s3_options

    bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
    opts = s3_options(s3_endpoint)
    mine = open_root(f"s3://{bucket}/data", opts)
    mine.fs.mkdir(bucket)
    mine.write_bytes_atomic("photos/a.jpg", b"jpeg")
    mine.write_bytes_atomic("notes.txt", b"mine")
    demo["storage_options"] = opts
    demo["output"] = f"s3://{bucket}/data"
    with pytest.raises(ConfigError, match=rf"output s3://{bucket}/data is a prefix with files of its own "
                       r"\(notes.txt, photos\) and no lift3d run"):  # fmt: skip
        runner.plan_input(RunConfig.model_validate(demo), False, False)
    assert mine.list() == ["notes.txt", "photos/a.jpg"]
    demo["output"] = f"s3://{bucket}/dat"  # a sibling prefix whose name the other's begins with
    assert runner.plan_input(RunConfig.model_validate(demo), False, False).n_todo == 2


def test_a_forced_run_over_a_renamed_manifest_keeps_the_roots_image_ids(demo, tmp_path):
    """QA: a root started from dup.jsonl (path-made ids `dup/...`) continued with --force-config from
    dup_fixed.jsonl named every image `dup_fixed/...` and lifted it again. A forced run of a source of the
    same type keeps the root's dataset name, and says so; source.dataset set names them as it says."""
    data = tmp_path / "data"
    rows = [
        {k: v for k, v in json.loads(line).items() if k != "image_id"}
        for line in (data / "frames.jsonl").read_text().splitlines()
    ]
    (data / "dup.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (data / "dup_fixed.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    demo["source"]["path"] = str(data / "dup.jsonl")
    first = runner.plan_input(RunConfig.model_validate(demo), False, False)
    assert first.table["image_id"].to_pylist() == ["dup/rgb/scene_0000.png", "dup/rgb/scene_0001.png"]
    demo["source"]["path"] = str(data / "dup_fixed.jsonl")
    forced = runner.plan_input(RunConfig.model_validate(demo), False, True)
    assert forced.table["image_id"].to_pylist() == first.table["image_id"].to_pylist()
    assert forced.notes == [
        "note: image ids keep this root's dataset name 'dup' (its first run's), not 'dup_fixed'; "
        "set source.dataset to name them otherwise"
    ]
    demo["source"]["dataset"] = "fixed"
    named = runner.plan_input(RunConfig.model_validate(demo), False, True)
    assert named.table["image_id"].to_pylist()[0] == "fixed/rgb/scene_0000.png" and not named.notes


def test_a_stopped_run_counts_the_commits_its_driver_did_not_see(tmp_path):
    """QA: a stopped run said "2 lifted" and journaled 2 while its write tasks, running when it stopped,
    committed 2 more as Ray stopped (status: done 4). Once Ray has stopped, the markers that name the run
    as their writer and that the driver neither had at its start nor received are counted in."""
    root = open_root(str(tmp_path / "out"))
    log = CommitLog(root)
    log.commit("old", [{"image_id": "d/0", "status": "ok"}], writer="_runs/earlier.json")
    journal = runner.RunJournal.start(root, "h", 6, False, False, 1.0e9)
    before = set(log.marker_files())
    seen = [{"image_id": "d/1", "status": "ok"}]
    log.commit("seen", seen, writer=journal.path)
    late = [{"image_id": "d/2", "status": "ok"}, {"image_id": "d/3", "status": "failed", "reason": "lift: x"}]
    log.commit("late", late, writer=journal.path)
    log.commit("other", [{"image_id": "d/4", "status": "ok"}], writer="_runs/another-driver.json")
    summary = runner.RunSummary(output=str(tmp_path / "out"), config_hash="h", total=6, ok=1)
    journal.end("interrupted", summary.ok, summary.failed, 3.0)
    stop = runner.Interrupted(summary, runner._LateCommits(log, journal, before, {log.marker_path("seen")}))
    assert stop.late_commits() == (1, 1)
    assert (summary.ok, summary.failed) == (2, 1)
    (rec,) = [r for r in runner.read_journal(root) if r["started_at"] == 1.0e9]
    assert (rec["outcome"], rec["ok"], rec["failed"]) == ("interrupted", 2, 1)
    assert runner.Interrupted(summary).late_commits() == (0, 0)  # a stop with nothing to look at


def test_skipped_annotations_of_several_runs_merge():
    one = {"annotations": 3, "scenes": 2, "kinds": {"bbox: bad": {"n": 3, "example": "bbox: bad x", "same": True}}}
    kinds = {
        "bbox: bad": {"n": 1, "example": "bbox: bad y", "same": True},
        "category": {"n": 1, "example": "category 9", "same": True},
    }
    two = {"annotations": 2, "scenes": 1, "kinds": kinds}
    got = runner.merged_skipped([one, None, two, {"annotations": "x"}])
    assert (got["annotations"], got["scenes"]) == (5, 3)
    assert list(got["kinds"]) == ["bbox: bad", "category"]
    assert got["kinds"]["bbox: bad"] == {"n": 4, "example": "bbox: bad x", "same": False}  # two wordings
    assert got["kinds"]["category"]["same"] is True
    assert runner.merged_skipped([None, {}]) is None


def test_each_write_result_row_names_its_task_s_marker_so_merged_batches_count_right(tmp_path):
    """Ray may hand the driver two write tasks' blocks as one batch: the key the driver rebuilt from the
    batch's ids named no marker, and a stopped run counted every commit it had received as a late one
    ("16 more committed: this run lifted 22 and failed 2 in all", of 16 images). Each row now names its
    task's marker, and those are the markers received."""
    root = open_root(str(tmp_path))
    a = runner._lift_write(_failed_batch(["d/a", "d/b"]), str(tmp_path), {}, LIFT_KWARGS, {})
    b = runner._lift_write(_failed_batch(["d/c"]), str(tmp_path), {}, LIFT_KWARGS, {})
    again = runner._lift_write(_failed_batch(["d/c"]), str(tmp_path), {}, LIFT_KWARGS, {})  # committed already
    merged = {k: np.concatenate([a[k], b[k]]) for k in a}
    assert set(merged["marker"]) == set(CommitLog(root).marker_files())
    assert list(again["marker"]) == list(b["marker"])


def test_a_commit_lost_to_this_run_s_own_retry_is_not_done_elsewhere(tmp_path, monkeypatch):
    """Ray re-ran a task whose first attempt was still writing: the retry's marker (this run's) wins;
    the images are this run's lifts, not another driver's."""
    ids = ["d/a"]
    real_commit = CommitLog.commit

    def retry_first(log, key, records, writer=None):
        real_commit(log, key, records, writer)  # the retry, same run
        return real_commit(log, key, records, writer)

    monkeypatch.setattr(CommitLog, "commit", retry_first)
    out = runner._lift_write(_failed_batch(ids), str(tmp_path), {}, LIFT_KWARGS, {}, run_id="_runs/me.json")
    assert list(out["elsewhere"]) == [False] and list(out["status"]) == ["failed"]


def test_a_dead_link_among_local_images_fails_alone(tmp_path):
    """One URL that is not there, before three local images, refused the whole job ("none of the first 1 is
    there: a wrong bucket or prefix?", QA). The first images are judged together when they fill the
    sample, or when the source has no local image: a typo'd bucket is still refused."""
    import functools
    import http.server
    import threading

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        (tmp_path / "there.png").write_bytes(b"x")
        base = f"http://127.0.0.1:{server.server_port}"

        def check(uris):
            runner._check_first_images("rows", pa.table({"uri": uris, "error": [""] * len(uris)}), None)

        check([f"{base}/gone.png", "/data/a.png", "/data/b.png", "/data/c.png"])  # the dead link's own failure
        check([f"{base}/gone.png", f"{base}/there.png"])  # one is there
        with pytest.raises(SourceError, match=r"rows: none of the first 2 is there \(http://.*/gone0.png, "):
            check([f"{base}/gone0.png", f"{base}/gone1.png"])  # no local image: the sample speaks for the source
        with pytest.raises(SourceError, match="rows: none of the first 5 is there"):
            check([f"{base}/gone{k}.png" for k in range(6)] + ["/data/a.png"])  # a full sample does too
    finally:
        server.shutdown()
        server.server_close()


def test_a_beat_into_a_root_without_its_run_json_is_not_written(tmp_path):
    """A beat recreated a deleted root's `_runs/`; on an object store (no stat per poll) the beat is where
    a run learns the root is gone."""
    import uuid

    from pipeline.writer import write_run_json

    root = open_root(f"memory://lift3d-gone-{uuid.uuid4().hex}")
    write_run_json(root, {"source": {"type": "folder", "path": "imgs"}}, "0123456789abcdef", {})
    journal = runner.RunJournal.start(root, "0123456789abcdef", 1, False, False, time.time() - 120)
    journal.beat()
    journal._beating.join(5)
    assert not journal.root_gone
    for rel in root.list():
        root.remove_many([rel])
    journal._beat_at = 0.0
    journal.beat()
    journal._beating.join(5)
    assert journal.root_gone and root.list() == []


def test_a_local_root_is_gone_after_two_looks_in_a_row(tmp_path):
    """On local disk the run stats run.json every ROOT_LOOK_S; one failed stat (a network file system's
    hiccup) does not stop it, two in a row do."""
    from pipeline.writer import write_run_json

    root = open_root(str(tmp_path / "r"))
    write_run_json(root, {"source": {"type": "folder", "path": "imgs"}}, "h", {})
    journal = runner.RunJournal.start(root, "h", 1, False, False, time.time())
    (tmp_path / "r" / "run.json").unlink()
    journal.look_for_root()
    assert not journal.root_gone
    journal.look_for_root()  # within ROOT_LOOK_S: not looked again
    assert not journal.root_gone and journal._missed == 1
    journal._looked_at -= runner.ROOT_LOOK_S
    journal.look_for_root()
    assert journal.root_gone
