"""Kill a run with SIGKILL at random moments, resume, and check exactly-once outputs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pyarrow.compute as pc
import pytest
import yaml

from pipeline.commits import CommitLog
from pipeline.demo import demo_config, write_demo_data
from pipeline.storage import open_root
from pipeline.writer import scene_dir

N = 60
SCENE_FILES = (
    "coord.npy",
    "color.npy",
    "normal.npy",
    "segment.npy",
    "instance.npy",
    "depth.png",
    "camera.json",
    "objects.json",
)
REPO = Path(__file__).resolve().parents[2]


def _write_cfg(data: Path, out: Path, path: Path) -> Path:
    raw = demo_config(data, out)
    raw["ray"] = {"num_cpus": 2, "rows_per_block": 4}
    # 250 ms of "model latency" per image spreads the commits over ~8 s, so kills land between
    # and during writes rather than before or after the whole burst, even when a busy machine
    # wakes the polling test late
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 0.25
    path.write_text(yaml.safe_dump(raw))
    return path


def _start(cfg: Path) -> subprocess.Popen:
    env = dict(os.environ, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_AUTH_MODE="disabled")
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "run", str(cfg), "--no-progress"],
        cwd=REPO,
        env=env,
        start_new_session=True,  # its own process group, so we can kill all of it
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _kill_all(proc: subprocess.Popen) -> None:
    """SIGKILL the run's process group and every descendant (Ray's raylet, workers)."""
    try:
        family = [proc.pid] + [c.pid for c in psutil.Process(proc.pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        family = [proc.pid]
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    for pid in family:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=30)
    deadline = time.time() + 30
    while time.time() < deadline and any(
        psutil.pid_exists(p) and psutil.Process(p).status() != "zombie" for p in family
    ):
        time.sleep(0.2)


def _committed(out: Path) -> int:
    """Images committed so far (cheap: markers hold 4 images each in this test; ok or failed)."""
    folder = out / "_commits"
    return 4 * sum(1 for n in os.listdir(folder) if n.endswith(".parquet")) if folder.is_dir() else 0


def _wait_for_commits(out: Path, n: int, proc: subprocess.Popen, timeout_s: float = 240) -> None:
    """Poll until at least n images are committed (or the run ends by itself)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        if _committed(out) >= n:
            return
        time.sleep(0.1)


def _run_to_end(cfg: Path) -> None:
    proc = _start(cfg)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-3000:]


def _snapshot(folder: Path) -> dict:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()
    }


def _scene_bytes(out: Path, image_id: str) -> dict:
    d = out / scene_dir(image_id)
    return {name: (d / name).read_bytes() for name in SCENE_FILES}


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_is_exactly_once(tmp_path):
    data = tmp_path / "data"
    write_demo_data(data, n=N, width=128, height=96, visibility=False)
    ids = [json.loads(x)["image_id"] for x in (data / "frames.jsonl").read_text().splitlines()]

    # the uninterrupted reference run
    ref_out = tmp_path / "ref"
    _run_to_end(_write_cfg(data, ref_out, tmp_path / "ref.yaml"))

    out = tmp_path / "out"
    cfg = _write_cfg(data, out, tmp_path / "run.yaml")
    before = _snapshot(data)
    rng = np.random.default_rng(1234)
    # Kill points by progress, not by clock (the machine may be busy): before Ray is up, then
    # once a random share of the images is committed — a random extra delay lands the kill
    # between, or in the middle of, scene writes and marker writes.
    # Each later target is a few blocks past the last kill's progress, so a kill that landed late
    # still leaves room for the next ones to land mid-run.
    progress = []
    for k in range(4):
        if k and progress[-1] >= N - 8:
            break
        proc = _start(cfg)
        if k == 0:
            time.sleep(0.3)
        else:
            _wait_for_commits(out, progress[-1] + int(rng.integers(4, 13)), proc)
            time.sleep(float(rng.uniform(0, 0.15)))  # up to ~one block per worker further
        _kill_all(proc)
        progress.append(len(CommitLog(open_root(str(out))).load().done) if (out / "run.json").exists() else 0)
    _run_to_end(cfg)

    assert _snapshot(data) == before  # the inputs were not touched
    table = CommitLog(open_root(str(out))).read_table()
    ok = table.filter(pc.equal(table["status"], "ok"))
    counts = {}
    for image_id in ok["image_id"].to_pylist():
        counts[image_id] = counts.get(image_id, 0) + 1
    assert set(counts) == set(ids)
    assert all(c == 1 for c in counts.values()), {k: c for k, c in counts.items() if c > 1}
    assert sum(0 < p < N for p in progress) >= 2, f"kills did not land mid-run: {progress}"
    # everything written lives under the output root's known folders
    top = {p.name for p in out.iterdir()}
    assert top <= {"run.json", "categories.json", "scenes", "index", "_commits", "_runs"}, top
    ended = [json.loads(p.read_text()).get("outcome") for p in sorted((out / "_runs").glob("*.json"))]
    assert ended[-1] == "finished" and set(ended[:-1]) <= {None}  # a SIGKILLed run journals no end
    for image_id in ids:
        assert _scene_bytes(out, image_id) == _scene_bytes(ref_out, image_id), image_id
    leftovers = [p for p in out.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]
    assert not leftovers, leftovers[:5]
