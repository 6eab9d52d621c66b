"""pipeline/bench.py's sequential loop: it replays runner.build_dataset's own batch functions
without Ray (PlanRecorder), so it breaks whenever the job's Dataset calls change. It did once,
unnoticed: `make bench` lost its Ray-vs-sequential rows when build_dataset began passing
repartition a keyword."""

import os

from pipeline import bench, runner
from pipeline.commits import CommitLog
from pipeline.demo import write_demo_data
from pipeline.storage import open_root


def test_the_sequential_loop_runs_the_ray_job_s_steps_and_commits_every_image(tmp_path):
    write_demo_data(tmp_path / "demo", n=5, width=64, height=48, visibility=False)
    res = bench.part_e2e_seq(tmp_path, {"rows_per_block": 2, "copy": None})
    assert (res["n"], res["ok"], res["rows_per_block"]) == (5, 5, 2)
    # the same steps, in the same order, as the Ray job's map_batches (runner.build_dataset)
    assert res["steps"][0] == "fetch" and res["steps"][-1] == "lift_write", res["steps"]
    assert set(res["cpu_ms_per_image_by_step"]) == set(res["steps"])
    (out,) = [p for p in tmp_path.iterdir() if p.name.endswith("_out")]
    assert len(CommitLog(open_root(str(out))).load().done) == 5
    assert runner.read_journal(open_root(str(out))) == []  # batch functions only: no driver ran


def test_the_memory_sampler_sees_a_peak_and_keeps_its_own_cpu_out_of_the_driver_s():
    import mmap
    import os
    import time

    import numpy as np
    import psutil

    sampler = bench.MemorySampler(interval_s=0.02, pss_every=3)
    base = psutil.Process().memory_info().rss
    sampler.start()
    # 64 MiB, touched, in a mapping of its own: numpy's arrays come from malloc, and this process may
    # already keep freed memory in its heap (part_e2e_seq above sets ray.heap_keep_mib, pipeline/heap.py)
    area = mmap.mmap(-1, 64 * 2**20)
    held = np.frombuffer(area, np.uint8)
    held[:] = 1
    time.sleep(0.3)
    del held
    area.close()
    time.sleep(0.1)
    mem = sampler.finish()
    assert mem["rss_mib"] * 2**20 >= base + 60 * 2**20
    assert 0 < mem["pss_mib"] <= mem["rss_mib"] + 1  # PSS splits shared pages: never above RSS
    assert mem["processes"] >= 1 and mem["sampler_cpu_s"] > 0
    own = sampler.cpu_by_process()[os.getpid()]
    times = psutil.Process().cpu_times()
    assert own[0] == "driver"
    assert abs((times.user + times.system - mem["sampler_cpu_s"]) - own[1]) < 0.05


def test_streaming_scaling_counts_the_work_of_one_and_two_processes():
    res = bench.streaming_scaling((1,), seconds=0.1)
    (row,) = res["sizes"]
    assert row["mib"] == 1 and row["one"] > 0 and row["two"] > 0
    assert row["ratio"] == row["two"] / row["one"]
    assert res["l3_mib"] is None or res["l3_mib"] > 0


def test_others_are_the_processes_that_ran_through_a_part_not_the_part_s_own():
    # The "others" column counted Ray's workers, and the kernel's writeback of our own fsyncs, as
    # other jobs' load (machine-wide /proc/stat less the waited-for children).
    import subprocess
    import sys
    import time

    spin = [sys.executable, "-c", "import time\nt = time.time()\nwhile time.time() - t < 0.6: pass"]
    other = subprocess.Popen(spin)  # an other job: running before the snapshot and after it
    try:
        time.sleep(0.1)
        before = bench.other_processes_cpu()
        part = subprocess.Popen(spin)  # the part's own work: starts and ends between the snapshots
        assert part.wait() == 0
        after = bench.other_processes_cpu()
    finally:
        other.wait()
    assert os.getpid() not in {pid for pid, _ in after}
    mine = [k for k in after if k[0] == other.pid]
    assert len(mine) == 1 and mine[0] in before
    assert after[mine[0]] - before[mine[0]] > 0.2  # its CPU between the snapshots counts
    # The part's own 0.6 s of spinning is not in it. (Judged by its pid: a sum over every process would
    # also hold whatever else the machine ran meanwhile, such as the tests' other worker.)
    assert part.pid not in {pid for pid, _ in before} | {pid for pid, _ in after}


def test_the_steady_rate_starts_once_every_task_at_once_has_committed_a_block():
    period, block = 1.5, 16
    # Two write tasks in step: commits in pairs at P, 2P, 3P, 4P, i.e. 32 images a period.
    in_step = [period * r for r in (1, 2, 3, 4) for _ in range(2)]
    assert bench.steady_span(in_step, [block] * 8, 2) == 2 * block / period
    # Counted from the first commit only, the second task's first block fell inside the window.
    assert bench.steady_span(in_step, [block] * 8, 1) == 7 * block / (3 * period)
    # Half a period apart, the same rate; a short last block counts its own images.
    staggered = sorted([period * r for r in (1, 2, 3, 4)] + [period * (r + 0.5) for r in (1, 2, 3, 4)])
    counts = [block] * 7 + [block // 2]
    assert bench.steady_span(staggered, counts, 2) == (5 * block + block // 2) / (3 * period)
    # Unordered input is ordered by time; too few commits, or none after the first round, give None.
    assert bench.steady_span(in_step[::-1], [block] * 8, 2) == 2 * block / period
    assert bench.steady_span([1.0, 2.0], [block, block], 2) is None
    assert bench.steady_span([1.0, 1.0, 1.0], [block] * 3, 2) is None


def test_the_steady_rate_reads_a_run_s_commit_markers(tmp_path):
    write_demo_data(tmp_path / "demo", n=6, width=64, height=48, visibility=False)
    bench.part_e2e_seq(tmp_path, {"rows_per_block": 2, "copy": None})
    (out,) = [p for p in tmp_path.iterdir() if p.name.endswith("_out")]
    stamps = CommitLog(open_root(str(out))).read_table(["committed_at"])["committed_at"].to_pylist()
    times = [r.timestamp() for r in stamps]
    rate = bench.steady_rate(out, 1)
    span = max(times) - min(times)
    assert len(times) == 6  # one row per image, three markers of two
    # 4 images committed after the first marker, over the markers' span (ms stamps: may be 0 on a fast run)
    assert rate == (4 / span if span > 0 else None)


def test_the_real_frames_masks_are_their_labelled_objects():
    """The bench's real-frame rows (SUN RGB-D's Kinect depth): each labelled object's mask, the pixels
    whose depth lies inside its 3D box, lifts to an object no taller than that box (the lift uses the
    labels' own gravity, so the box stands upright in the world) and, for most, nearly as tall (some
    are cut by the image's edge or hidden behind others)."""
    import json

    import numpy as np

    from operators.stages.lift import LiftStage
    from pipeline.eval import convert_rgbd_manifest
    from tests.rgbd_frames import shared_data_or_skip

    shared = shared_data_or_skip()
    frames = bench.real_frames(shared)
    assert len(frames) == 4
    rows = {r["image_id"]: r for r in convert_rgbd_manifest(shared / "rgbd_manifest.json")[0]}
    stage = LiftStage(categories=frames[0][1], fusion_method="mean_ratio")
    ratios = []
    for image_id, _categories, batches in frames:
        boxes = rows[image_id]["boxes_3d"]
        assert len(json.loads(batches["masks"]["annotations"][0])) == len(boxes)
        assert json.loads(batches["none"]["annotations"][0]) == []
        scene = stage.lift_row(batches["masks"], 0)
        assert len(scene["objects"]) == len(boxes)
        for obj in scene["objects"]:
            corners = np.asarray(boxes[obj["annotation_id"] - 1]["corners_cam"])
            height = float(np.linalg.norm(corners[0] - corners[4]))
            assert obj["height_m"] <= height + 0.01, (image_id, obj["category"])
            ratios.append(obj["height_m"] / height)
        lifted = stage.lift_row(batches["boxes"], 0)
        assert len(lifted["objects"]) == len(boxes)  # a frustum box each
    assert np.median(ratios) > 0.85
