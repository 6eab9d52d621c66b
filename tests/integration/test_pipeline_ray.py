"""The real pipeline on a real local Ray: end to end, resume, config guard, per-image failures."""

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline import runner
from pipeline.cli import app
from pipeline.commits import CommitLog
from pipeline.config import ConfigError, RunConfig
from pipeline.demo import demo_config, write_demo_data
from pipeline.storage import open_root
from pipeline.writer import load_scene, read_index, scene_dir

N = 200


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo")
    write_demo_data(folder, n=N, width=128, height=96, visibility=False)
    return folder


def _cfg(data, out, **patch) -> RunConfig:
    raw = demo_config(data, out)
    raw["ray"]["rows_per_block"] = 8
    for k, v in patch.items():
        raw[k] = v
    return RunConfig.model_validate(raw)


def test_lifts_a_few_hundred_images_then_resumes_with_nothing_to_do(ray_local, demo_data, tmp_path):
    out = tmp_path / "out"
    cfg = _cfg(demo_data, out)
    s = runner.run(cfg, progress=False)
    assert (s.ok, s.failed, s.total) == (N, 0, N), s.failures
    state = CommitLog(open_root(str(out))).load()
    ids = [json.loads(line)["image_id"] for line in (demo_data / "frames.jsonl").read_text().splitlines()]
    assert state.done == set(ids)
    root = open_root(str(out))
    assert read_index(root).num_rows == N
    truth = json.loads((demo_data / "truth.json").read_text())
    for image_id in ids[:: N // 10]:
        scene = load_scene(root, image_id)
        n = len(scene["coord"])
        assert n > 1000 and scene["color"].shape == (n, 3) and scene["instance"].shape == (n,)
        assert scene["camera"]["camera_height_m"] == pytest.approx(truth[image_id]["camera_height_m"], abs=0.02)
        assert scene["depth_mm"].shape == (96, 128)
    markers = set(CommitLog(root).keys())

    again = runner.run(cfg, progress=False)
    assert (again.ok, again.failed, again.skipped_done) == (0, 0, N)
    assert set(CommitLog(root).keys()) == markers  # no new marker


def test_a_different_config_is_refused_unless_forced(ray_local, demo_data, tmp_path):
    out = tmp_path / "out"
    runner.run(_cfg(demo_data, out, limit=4), progress=False)
    other = _cfg(demo_data, out, limit=8, filters={"far_m": 5.0})
    with pytest.raises(ConfigError, match="--force-config"):
        runner.run(other, progress=False)
    s = runner.run(other, force_config=True, progress=False)
    assert s.skipped_done == 4 and s.ok == 8
    # Each scene names the config it was made with; status says the root holds two.
    root = open_root(str(out))
    index = read_index(root).to_pylist()
    by_hash: dict = {}
    for row in index:
        assert load_scene(root, row["image_id"])["camera"]["config_hash"] == row["config_hash"]
        by_hash[row["config_hash"]] = by_hash.get(row["config_hash"], 0) + 1
    first = json.loads((out / "run.json").read_text())["config_hash"]
    assert by_hash == {first: 4, runner.config_hash(other): 8}
    st = runner.status(str(out))
    assert st["config_hashes"] == {first: 1, runner.config_hash(other): 1}


def test_status_counts_a_forced_runs_source(ray_local, demo_data, tmp_path):
    """QA: a --force-config run over another manifest (its first 4 rows of 6 under new ids, limit 3)
    said "6 more to lift", and status, counting against run.json's (the first run's) source, said
    "remaining 0": a scheduler polling it would have stopped. It counts against the latest run's."""
    out = tmp_path / "out"
    runner.run(_cfg(demo_data, out, limit=2), progress=False)
    rows = [json.loads(line) for line in (demo_data / "frames.jsonl").read_text().splitlines()]
    moved = tmp_path / "moved.jsonl"
    at = {"image": "", "depth": ""}  # the files stay where they are: absolute paths
    more = [{**r, **{k: f"{demo_data}/{r[k]}" for k in at}, "image_id": f"m/{n}"} for n, r in enumerate(rows[:6])]
    moved.write_text("".join(json.dumps(r) + "\n" for r in more))
    source = {"type": "manifest", "path": str(moved), "categories": str(demo_data / "categories.json")}
    other = _cfg(demo_data, out, limit=3, source=source)
    s = runner.run(other, force_config=True, progress=False)
    assert (s.ok, s.total) == (3, 6), s.failures
    st = runner.status(str(out))
    assert (st["done"], st["total"], st["remaining"], st["source_of"]) == (5, 6, 3, "latest run")
    assert st["not_in_source"] == 2  # the first run's two, under their own ids
    res = CliRunner().invoke(app, ["status", str(out)])
    assert "remaining 3  (of 6 in the latest run's source (--force-config: not run.json's))" in res.output


def test_bad_rows_are_recorded_and_retried_only_on_request(ray_local, demo_data, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(demo_data, data)
    lines = (data / "frames.jsonl").read_text().splitlines()[:6]
    rows = [json.loads(x) for x in lines]
    rows[1]["image"] = "rgb/does_not_exist.png"
    (data / "rgb" / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    rows[2]["image"] = "rgb/corrupt.png"
    small = np.zeros((10, 10), np.uint16)
    import cv2

    cv2.imwrite(str(data / "depth" / "small.png"), small)
    rows[3]["depth"] = "depth/small.png"
    rows[4]["K"] = [0, 0, 1, 1]
    (data / "frames.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    out = tmp_path / "out"
    cfg = _cfg(data, out)
    s = runner.run(cfg, progress=False)
    assert (s.ok, s.failed) == (2, 4)
    state = CommitLog(open_root(str(out))).load()
    reasons = {k: v for k, v in state.failed.items()}
    assert "missing file" in reasons[rows[1]["image_id"]]
    assert "corrupt" in reasons[rows[2]["image_id"]] or "decodable" in reasons[rows[2]["image_id"]]
    assert "10x10" in reasons[rows[3]["image_id"]]
    assert "focal" in reasons[rows[4]["image_id"]]
    # nothing written for failed rows
    for r in rows[1:5]:
        assert not (out / scene_dir(r["image_id"])).exists()

    again = runner.run(cfg, progress=False)
    assert (again.ok, again.failed, again.skipped_done) == (0, 0, 6)
    retried = runner.run(cfg, retry_failed=True, progress=False)
    assert (retried.ok, retried.failed, retried.skipped_done) == (0, 4, 2)
    state = CommitLog(open_root(str(out))).load()
    assert all(state.attempts[r["image_id"]] == 2 for r in rows[1:5])


def test_cli_run_then_status(ray_local, demo_data, tmp_path):
    import yaml
    from typer.testing import CliRunner

    from pipeline.cli import app

    raw = demo_config(demo_data, tmp_path / "out")
    raw["limit"] = 5
    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    cli = CliRunner()
    res = cli.invoke(app, ["run", str(cfg), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "lifted 5 scene(s), 0 failed, 0 already done (of 200 in the source)" in res.output
    res = cli.invoke(app, ["status", str(tmp_path / "out"), "--json"])
    st = json.loads(res.output)
    assert (st["done"], st["failed"], st["total"], st["remaining"]) == (5, 0, 200, 195)
    res = cli.invoke(app, ["status", str(tmp_path / "out")])
    assert "done      5" in res.output and "remaining 195" in res.output
    res = cli.invoke(app, ["run", str(cfg), "--no-progress", "--limit", "1"])  # the option wins over the file's
    assert res.exit_code == 0 and "lifted 1 scene(s), 0 failed, 5 already done (of 200 in the source)" in res.output
    res = cli.invoke(app, ["status", str(tmp_path / "out")])
    assert "done      6" in res.output and "(latest run: 1 image in " in res.output, res.output


def test_status_says_what_ended_a_run_that_failed(ray_local, demo_data, tmp_path, monkeypatch):
    """`lift3d status` said only "last run ... error" (QA): the journal now keeps what ended it. (Here the
    cluster's check of GPUs, after Ray has started, as on a machine whose GPUs lift3d cannot count.)"""
    from typer.testing import CliRunner

    from pipeline.cli import app
    from pipeline.config import ConfigError

    monkeypatch.setattr(runner, "local_gpus", lambda: float("inf"))
    raw = demo_config(demo_data, tmp_path / "out")
    raw["stages"]["metric_depth"] = {"backend": "crashtest", "resources": {"num_gpus": 1}}  # the local Ray has none
    with pytest.raises(ConfigError, match="resources this Ray cluster lacks"):
        runner.run(RunConfig.model_validate(raw), progress=False)
    last = runner.status(str(tmp_path / "out"))["last_run"]
    assert last["outcome"] == "error"
    assert last["error"].startswith("ConfigError: the config asks for resources this Ray cluster lacks")
    res = CliRunner().invoke(app, ["status", str(tmp_path / "out")])
    assert "): error (ConfigError: the config asks for resources this Ray cluster lacks" in res.output, res.output


def test_a_stalled_run_fails_with_a_clear_message(ray_local, demo_data, tmp_path):
    raw = demo_config(demo_data, tmp_path / "out")
    raw["limit"] = 2
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 6  # a "model" slower than the stall timeout
    raw["ray"]["stall_timeout_s"] = 2
    with pytest.raises(runner.StallError, match="no image finished in 2s"):
        runner.run(RunConfig.model_validate(raw), progress=False)


def test_results_reach_the_driver_as_each_write_task_commits(ray_local, demo_data, tmp_path, monkeypatch):
    """The bar and the journal follow the commits: one result per write task (rows_per_block rows),
    delivered when that task commits, not when the next one does (Ray Data's prefetching held each
    result back until the next task finished; misaligned blocks merged two tasks' results)."""
    import time

    raw = demo_config(demo_data, tmp_path / "out")
    raw["limit"] = 12
    raw["ray"]["rows_per_block"] = 4
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 0.6  # 2.4 s a task: 3 tasks on 2 CPUs end apart
    arrivals = []
    watch = runner._watch

    def timed(batches, timeout, check, ended=None):
        for b in watch(batches, timeout, check, ended):
            arrivals.append((time.time(), [str(i) for i in b["image_id"]]))
            yield b

    monkeypatch.setattr(runner, "_watch", timed)
    monkeypatch.setattr(runner, "COMPACT_AT", 2)  # and the end of the run folds markers and index parts
    import signal

    before = signal.getsignal(signal.SIGTERM)
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert signal.getsignal(signal.SIGTERM) is before  # the run's SIGTERM handler lasts only the run
    assert s.ok == 12
    assert [len(ids) for _, ids in arrivals] == [4, 4, 4]
    log = CommitLog(open_root(str(tmp_path / "out"))).read_table(["image_id", "committed_at"]).to_pylist()
    committed = {r["image_id"]: r["committed_at"].timestamp() for r in log}
    lags = [t - committed[ids[0]] for t, ids in arrivals]
    ends = sorted({round(committed[ids[0]], 1) for _, ids in arrivals})
    assert ends[-1] - ends[0] > 1.5, ends  # some task committed well after another (else nothing is shown)
    assert max(lags) < 1.0, lags
    root = open_root(str(tmp_path / "out"))
    assert [p.rsplit("/", 1)[-1][:10] for p in root.list("index")] == ["compacted-"]
    assert len(CommitLog(root).marker_files()) == 1
    assert sorted(read_index(root)["image_id"].to_pylist()) == sorted(committed)


def test_a_root_written_at_an_older_outputs_revision_says_so(ray_local, demo_data, tmp_path):
    """A run continuing a root whose scenes an older lift3d wrote (journaled without outputs_rev)
    says the two revisions may differ; its own scenes name their revision in camera.json."""
    from pipeline.writer import OUTPUTS_REV, load_scene

    out = tmp_path / "out"
    root = open_root(str(out))
    old = runner.RunJournal.start(root, "h", 4, False, False, 1000.0)
    del old.doc["outputs_rev"]
    old.end("finished", 4, 0, 5.0)
    notes = []
    s = runner.run(_cfg(demo_data, out, limit=8), progress=False, warn=notes.append)
    assert s.ok == 8
    assert any(f"outputs revision 1; this lift3d writes revision {OUTPUTS_REV}" in n for n in notes), notes
    some = next(iter(CommitLog(root).load().done))
    assert load_scene(root, some)["camera"]["outputs_rev"] == OUTPUTS_REV
    notes.clear()
    fresh = tmp_path / "fresh"
    runner.run(_cfg(demo_data, fresh, limit=2), progress=False, warn=notes.append)
    assert notes == []  # a root of one revision: nothing to say


def test_a_finished_root_whose_compaction_was_killed_is_compacted_by_the_next_run(ray_local, tmp_path, monkeypatch):
    """Killed during its end-of-run compaction, a run left every image committed and the markers
    unfolded; each later run had nothing to do and returned before compacting, so none ever did (QA)."""
    write_demo_data(tmp_path / "d", n=8, width=64, height=48, visibility=False)
    raw = demo_config(tmp_path / "d", tmp_path / "out")
    raw["ray"]["rows_per_block"] = 2
    monkeypatch.setattr(runner, "COMPACT_AT", 10**6)  # as if killed before it folded anything
    assert runner.run(RunConfig.model_validate(raw), progress=False).ok == 8
    root = open_root(str(tmp_path / "out"))
    assert len(CommitLog(root).marker_files()) == 4
    monkeypatch.setattr(runner, "COMPACT_AT", 2)
    again = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (again.ok, again.skipped_done) == (0, 8)
    assert [p.rsplit("/", 1)[-1][:10] for p in CommitLog(root).marker_files()] == ["compacted-"]
    assert [p.rsplit("/", 1)[-1][:10] for p in root.list("index")] == ["compacted-"]
    assert len(CommitLog(root).load().done) == 8


def test_a_depth_stage_reads_a_file_column_of_its_own(ray_local, demo_data, tmp_path):
    """A depth stage's `column` other than depth/depth_rel/depth_metric (a second sensor, a copy in
    metres) was neither resolved against the manifest's folder nor fetched: every row failed with
    "source row has no 'depth_m' file". A float .npy of its own is metres (the row's depth_scale
    is the depth PNG's)."""
    import cv2

    rows = [json.loads(line) for line in (demo_data / "frames.jsonl").read_text().splitlines()[:6]]
    (tmp_path / "m").mkdir()
    for n, row in enumerate(rows):
        for k in ("image", "depth"):
            row[k] = str(demo_data / row[k])
        depth = cv2.imread(row["depth"], cv2.IMREAD_UNCHANGED).astype(np.float32) / row["depth_scale"]
        np.save(tmp_path / "m" / f"{n}.npy", depth)
        row["depth_m"] = f"m/{n}.npy"  # relative to the manifest
    (tmp_path / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    raw = demo_config(demo_data, tmp_path / "out")
    raw["source"]["path"] = str(tmp_path / "frames.jsonl")
    raw["stages"]["metric_depth"] = {"backend": "input", "column": "depth_m"}
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (6, 0), s.failures
    truth = json.loads((demo_data / "truth.json").read_text())
    root = open_root(str(tmp_path / "out"))
    for row in rows:
        cam = load_scene(root, row["image_id"])["camera"]
        assert cam["camera_height_m"] == pytest.approx(truth[row["image_id"]]["camera_height_m"], abs=0.02)


def test_a_root_deleted_mid_run_stops_the_run(ray_local, demo_data, tmp_path, monkeypatch):
    """`rm -rf` of the root while a run wrote into it: the workers made a bare folder of it again, the run
    ended "lifted 15, failed 1" with exit 0, and `lift3d status` said it held no run (QA). The run looks
    for its run.json and stops, naming the cause, and writes no end record into the folder."""
    raw = demo_config(demo_data, tmp_path / "out")
    raw["limit"] = 48  # 12 tasks of 2 s on 2 CPUs: the run lasts well past the two looks (ROOT_LOOK_S apart)
    raw["ray"]["rows_per_block"] = 4
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 0.5
    watch = runner._watch

    def deleting(batches, timeout, check, ended=None):
        for n, b in enumerate(watch(batches, timeout, check, ended)):
            if n == 0:
                shutil.rmtree(tmp_path / "out")
            yield b

    monkeypatch.setattr(runner, "_watch", deleting)
    with pytest.raises(runner.RootGone, match=f"the output root {tmp_path / 'out'} lost its run.json mid-run"):
        runner.run(RunConfig.model_validate(raw), progress=False)
    assert not (tmp_path / "out" / "run.json").exists() and not (tmp_path / "out" / "_runs").exists()
