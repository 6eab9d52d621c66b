"""A model stage whose worker process dies on one image: Ray restarts it, the pipeline isolates
the image, records it as failed, and lifts every other image."""

import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline import runner
from pipeline.commits import CommitLog
from pipeline.config import RunConfig
from pipeline.demo import demo_config, write_demo_data
from pipeline.storage import open_root
from pipeline.writer import load_scene


def test_worker_crash_on_one_image_is_isolated_and_recorded(ray_local, tmp_path):
    data, rows, bad = _marked_demo(tmp_path)
    raw = demo_config(data, tmp_path / "out")
    raw["stages"]["relative_depth"] = None
    raw["stages"]["metric_depth"] = {
        "backend": "crashtest",
        "batch_size": 4,
        "resources": {"num_cpus": 0.5, "concurrency": 1},
    }
    raw["ray"]["rows_per_block"] = 4
    # An earlier job stopped with a batch in flight left its record; those images are batched afresh.
    stale = tmp_path / "out" / "_crashes" / "metric_depth-0123456789abcdef-a1.json"
    stale.parent.mkdir(parents=True)
    stale.write_text(json.dumps({"mode": "single", "in_flight": rows[0]["image_id"], "crashes": {}, "t": 1.0}))
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (7, 1), s.failures
    state = CommitLog(open_root(str(tmp_path / "out"))).load()
    assert "worker process died 2 times" in state.failed[bad["image_id"]]
    assert state.done == {r["image_id"] for r in rows} - {bad["image_id"]}
    assert not list((tmp_path / "out" / "_crashes").glob("*.json"))  # no record left behind, the stale one gone

    again = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (again.ok, again.failed, again.skipped_done) == (0, 0, 8)  # no new attempt on the failure


def test_stage_runtime_env_reaches_its_actors(ray_local, tmp_path):
    """A stage's `runtime_env` (here env_vars) is passed to its actor pool: the crashtest backend
    reads its depth from a variable only that runtime_env sets."""
    data = tmp_path / "data"
    write_demo_data(data, n=2, width=64, height=48, visibility=False)
    raw = demo_config(data, tmp_path / "out")
    raw["stages"]["relative_depth"] = None
    raw["stages"]["metric_depth"] = {
        "backend": "crashtest",
        "options": {"depth_m_env": "LIFT3D_TEST_DEPTH_M"},
        "resources": {"num_cpus": 0.5, "concurrency": 1},
        "runtime_env": {"env_vars": {"LIFT3D_TEST_DEPTH_M": "4.25"}},
    }
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (2, 0), s.failures
    root = open_root(str(tmp_path / "out"))
    for iid in CommitLog(root).load().done:
        depth = load_scene(root, iid)["depth_mm"]
        assert int(np.median(depth[depth > 0])) == 4250


def test_stale_crash_records_are_cleared_but_a_later_start_keeps_its_own(tmp_path):
    root = open_root(str(tmp_path))
    old = {"mode": "batch", "t": 100.0}
    root.write_bytes_atomic("_crashes/old.json", json.dumps(old).encode())
    root.write_bytes_atomic("_crashes/pre-t.json", json.dumps({"mode": "batch"}).encode())  # older version
    root.write_bytes_atomic("_crashes/torn.json", b'{"mode": "ba')
    root.write_bytes_atomic("_crashes/later.json", json.dumps({"mode": "batch", "t": 300.0}).encode())
    assert runner.clear_stale_crash_records(root, before=200.0) == 3
    assert root.list("_crashes") == ["_crashes/later.json"]
    assert runner.clear_stale_crash_records(open_root(str(tmp_path / "none")), before=200.0) == 0


def test_a_model_failing_every_image_stops_the_run_and_a_retry_lifts_them(ray_local, tmp_path):
    """ray.max_error_streak: a model that fails every call (as a GPU left in an error state) stops
    the run with the cause instead of recording every image as failed; after the fix, --retry-failed
    lifts them. The fault comes from the stage's runtime_env, which the config hash leaves out."""
    data = tmp_path / "data"
    write_demo_data(data, n=48, width=64, height=48, visibility=False)
    raw = demo_config(data, tmp_path / "out")
    raw["stages"]["relative_depth"] = None
    metric = {"backend": "crashtest", "options": {"raise_env": "LIFT3D_TEST_FAULT"}, "batch_size": 4}
    raw["stages"]["metric_depth"] = {
        **metric,
        "resources": {"num_cpus": 0.5, "concurrency": 1},
        "runtime_env": {"env_vars": {"LIFT3D_TEST_FAULT": "CUDA error: an illegal memory access was encountered"}},
    }
    raw["ray"].update(rows_per_block=4, max_error_streak=6)
    with pytest.raises(runner.ErrorStreak) as stopped:
        runner.run(RunConfig.model_validate(raw), progress=False)
    assert "metric_depth: unexpected RuntimeError: CUDA error: an illegal memory access" in str(stopped.value)
    s = stopped.value.summary
    assert s.ok == 0 and s.failed >= 6
    root = open_root(str(tmp_path / "out"))
    state = CommitLog(root).load()
    assert not state.done and len(state.failed) >= 6
    (journal,) = runner.read_journal(root)
    assert journal["outcome"] == "stopped: error streak" and journal["failed"] == s.failed

    # run() returned once the execution had ended (its actors killed, its tasks cancelled). A task
    # cancelled mid-commit may still finish it: wait until nothing of the run holds a CPU, so no
    # commit of it races the retry's (a quiet window of 6 s was not enough on a loaded CI machine).
    deadline = time.time() + 180
    while ray_local.available_resources().get("CPU", 0) < ray_local.cluster_resources()["CPU"]:
        assert time.time() < deadline, f"the stopped run still holds CPUs: {ray_local.available_resources()}"
        time.sleep(0.5)
    assert len(CommitLog(root).load().failed) < 48  # the other images were never tried
    fixed = {**metric, "resources": {"num_cpus": 0.5, "concurrency": 1}}
    fault = raw["stages"]["metric_depth"]
    raw["stages"]["metric_depth"] = fixed
    again = runner.run(RunConfig.model_validate(raw), retry_failed=True, progress=False)
    # all 48 lifted by the retry: nothing of the stopped run went on committing behind its back
    assert (again.ok, again.failed, again.done_elsewhere) == (48, 0, 0), again

    # The command: exit 1 and what to do, without a traceback.
    raw["stages"]["metric_depth"] = fault
    raw["output"] = str(tmp_path / "out2")
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump(raw))
    res = subprocess.run(
        [sys.executable, "-m", "pipeline", "run", str(config), "--no-progress", "--set", "ray.max_error_streak=4"],
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2])),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 1, res.stderr
    assert "failed unexpectedly with none lifted" in res.stderr and "(ray.max_error_streak=4)" in res.stderr
    assert "unexpected RuntimeError: CUDA error" in res.stderr and "rerun with --retry-failed" in res.stderr
    assert "This run lifted 0 and recorded" in res.stderr and "Traceback" not in res.stderr


def test_a_worker_broken_for_good_restarts_itself_and_its_last_batch_is_retried(ray_local, tmp_path):
    """ray.restart_worker_after: a model worker whose every call fails unexpectedly (its process
    holds a broken GPU context; the next process works) exits after 3 such batches; Ray starts it
    afresh and the third batch is retried there. Without it, that worker failed every image it was
    given to the end of the job. A fault the fresh process has too (not the process's) restarts
    it once, not every third batch: the retry fails again and the worker restarts no more."""
    data = tmp_path / "data"
    write_demo_data(data, n=24, width=64, height=48, visibility=False)
    poison, starts = tmp_path / "poison", tmp_path / "starts"
    raw = demo_config(data, tmp_path / "out")
    raw["stages"]["relative_depth"] = None
    raw["stages"]["metric_depth"] = {
        "backend": "crashtest",
        "options": {"poison_file": str(poison), "starts_file": str(starts)},
        "batch_size": 4,
        "resources": {"num_cpus": 0.5, "concurrency": 1},
    }
    raw["ray"].update(rows_per_block=4, max_error_streak=0)
    poison.touch()
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (16, 8), s  # two batches failed; the third was retried by the new worker
    assert not poison.exists() and len(starts.read_text().split()) == 2
    state = CommitLog(open_root(str(tmp_path / "out"))).load()
    assert len(state.done) == 16 and len(state.failed) == 8
    assert all("unexpected RuntimeError: CUDA error" in r and "(this process only)" in r for r in state.failed.values())
    assert not open_root(str(tmp_path / "out")).list("_crashes")  # the retried batch's record is gone

    poison.touch()
    raw["output"] = str(tmp_path / "never")
    raw["ray"]["restart_worker_after"] = 0
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (0, 24), s  # the broken worker kept failing everything

    # Every process fails (the fault is in the environment): one restart, then none.
    starts.unlink()
    raw["output"] = str(tmp_path / "everywhere")
    raw["ray"]["restart_worker_after"] = 3
    raw["stages"]["metric_depth"]["options"] = {"raise_env": "LIFT3D_TEST_FAULT", "starts_file": str(starts)}
    raw["stages"]["metric_depth"]["runtime_env"] = {"env_vars": {"LIFT3D_TEST_FAULT": "RuntimeError in every process"}}
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (0, 24), s
    assert len(starts.read_text().split()) == 2  # 6 batches: without the rule, a restart every third


def _marked_demo(tmp_path):
    """Demo frames with the crash marker on one image; (data folder, that image's row)."""
    data = tmp_path / "data"
    write_demo_data(data, n=8, width=96, height=72, visibility=False)
    rows = [json.loads(x) for x in (data / "frames.jsonl").read_text().splitlines()]
    bad = rows[5]
    img = cv2.imread(str(data / bad["image"]))
    img[0, 0] = (255, 0, 255)  # BGR magenta: the crash marker
    cv2.imwrite(str(data / bad["image"]), img)
    return data, rows, bad


def test_an_image_that_kills_a_task_step_is_isolated_and_recorded(ray_local, tmp_path):
    """The crash in the steps that run as Ray tasks (here a cheap stage, as a segfaulting decoder or the
    OOM killer in the lift would be): Ray retries those tasks for ever, and the batch used to die on
    the image again and again until the stall timeout."""
    data, rows, bad = _marked_demo(tmp_path)
    raw = demo_config(data, tmp_path / "out")
    raw["stages"]["relative_depth"] = None
    raw["stages"]["metric_depth"] = {"backend": "crashtest_task"}
    raw["ray"]["rows_per_block"] = 4
    raw["ray"]["stall_timeout_s"] = 120  # a loop of deaths fails the test in minutes, not 30
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (7, 1), s.failures
    state = CommitLog(open_root(str(tmp_path / "out"))).load()
    reason = state.failed[bad["image_id"]]
    assert reason.startswith(
        "task steps fetch+decode+intrinsics+metric_depth+gravity+lift: the worker process died 2 times with this "
        "image alone and once with its batch"
    )
    assert state.done == {r["image_id"] for r in rows} - {bad["image_id"]}
    assert not (tmp_path / "out" / "_crashes").exists()  # each batch's record went with it, then the folder
    again = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (again.ok, again.failed, again.skipped_done) == (0, 0, 8)


def test_a_task_step_crash_before_a_model_stage(ray_local, tmp_path):
    """The crash in a group of task steps whose batch then goes to a model actor: the image's row goes on
    with its reason, the actor passes it through, the write records it."""
    import torch

    class Down(torch.nn.Module):
        def forward(self, image):
            return image[:, :1, 0, 0] * 0.0 + torch.tensor([[0.0, 1.0, 0.0]])

    model = tmp_path / "g.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            Down(),
            (torch.randn(2, 3, 16, 16),),
            str(model),
            input_names=["image"],
            output_names=["g_cam"],
            dynamic_axes={"image": {0: "B"}, "g_cam": {0: "B"}},
            dynamo=False,
        )
    data, rows, bad = _marked_demo(tmp_path)
    raw = demo_config(data, tmp_path / "out")
    raw["stages"]["relative_depth"] = None
    raw["stages"]["metric_depth"] = {"backend": "crashtest_task"}
    raw["stages"]["gravity"] = {
        "backend": "onnx",
        "model": str(model),
        "options": {"input_size": [16, 16]},
        "resources": {"num_cpus": 0.5, "concurrency": 1},
    }
    raw["ray"]["rows_per_block"] = 4
    raw["ray"]["stall_timeout_s"] = 120
    s = runner.run(RunConfig.model_validate(raw), progress=False)
    assert (s.ok, s.failed) == (7, 1), s.failures
    state = CommitLog(open_root(str(tmp_path / "out"))).load()
    assert state.failed[bad["image_id"]].startswith("task steps fetch+decode+intrinsics+metric_depth: the worker")
    assert state.done == {r["image_id"] for r in rows} - {bad["image_id"]}


def test_a_job_s_dataset_drops_reservations_for_tasks_only_and_lets_the_repartition_run_ahead(ray_local, tmp_path):
    """Only the job's own dataset loses them (they held CPUs back from the write tasks); one with a model
    actor keeps them, and the process's DataContext is left as it was. Both let the streaming repartition's
    task run ahead by STREAM_BUFFER_BLOCKS blocks (held at 2, it kept a CPU from the first task steps)."""
    from ray.data import DataContext

    data = tmp_path / "data"
    write_demo_data(data, n=2, width=64, height=48, visibility=False)
    tasks = RunConfig.model_validate(demo_config(data, tmp_path / "a"))
    ds = runner.build_dataset(tasks, runner.plan_input(tasks, False, False))
    assert ds.context.op_resource_reservation_enabled is False
    assert DataContext.get_current().op_resource_reservation_enabled is True
    buffered = ds.context._max_num_blocks_in_streaming_gen_buffer
    assert buffered == runner.STREAM_BUFFER_BLOCKS > DataContext.get_current()._max_num_blocks_in_streaming_gen_buffer
    raw = demo_config(data, tmp_path / "b")
    raw["stages"]["metric_depth"] = {"backend": "crashtest", "resources": {"num_cpus": 0.5, "concurrency": 1}}
    actors = RunConfig.model_validate(raw)
    ds = runner.build_dataset(actors, runner.plan_input(actors, False, False))
    assert ds.context.op_resource_reservation_enabled is True
    assert ds.context._max_num_blocks_in_streaming_gen_buffer == runner.STREAM_BUFFER_BLOCKS
