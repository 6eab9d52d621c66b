"""`lift3d submit` against a real `ray start --head` cluster on 127.0.0.1."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml

from pipeline.commits import CommitLog
from pipeline.demo import demo_config, write_demo_data
from pipeline.storage import open_root

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """(dashboard address, env, GCS address) of a `ray start --head` cluster, started in a folder of
    its own: its workers' working directory is none of the tests'."""
    head_cwd = tmp_path_factory.mktemp("head_cwd")
    ray_bin = Path(sys.executable).with_name("ray")
    # As a user who activated the venv before `ray start`: job drivers run its `python`.
    path = f"{ray_bin.parent}{os.pathsep}{os.environ.get('PATH', '')}"
    env = dict(os.environ, PATH=path, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_AUTH_MODE="disabled")
    gcs, dash = _free_port(), _free_port()
    temp = Path("/tmp") / f"ray_head_{os.getpid()}"
    cmd = [
        str(ray_bin), "start", "--head", "--num-cpus=2", "--node-ip-address=127.0.0.1",
        f"--port={gcs}", "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
        "--disable-usage-stats", f"--temp-dir={temp}", "--block",
        # its own agent ports: the test session's local Ray already holds the defaults
        f"--dashboard-agent-listen-port={_free_port()}", f"--dashboard-agent-grpc-port={_free_port()}",
        f"--metrics-export-port={_free_port()}", f"--runtime-env-agent-port={_free_port()}",
    ]  # fmt: skip
    # --block keeps `ray start` in the foreground as the parent of this cluster's processes, so
    # the fixture can stop exactly this cluster (`ray stop` would stop every Ray on the machine,
    # the test session's own included).
    head = subprocess.Popen(
        cmd, cwd=head_cwd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    address = f"http://127.0.0.1:{dash}"
    try:
        _wait_for_jobs_api(address, head)
        yield address, env, f"127.0.0.1:{gcs}"
    finally:
        _kill_tree(head)
        shutil.rmtree(temp, ignore_errors=True)


def _wait_for_jobs_api(address: str, head: subprocess.Popen, timeout_s: float = 90) -> None:
    from ray.job_submission import JobSubmissionClient

    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if head.poll() is not None:
            raise RuntimeError(f"ray start exited with {head.returncode}")
        try:
            JobSubmissionClient(address).list_jobs()
            return
        except Exception:  # noqa: BLE001 - not up yet: connection refused, 503, ...
            time.sleep(1)
    raise TimeoutError(f"the Ray Jobs API at {address} did not come up in {timeout_s}s")


def _kill_tree(proc: subprocess.Popen) -> None:
    try:
        root = psutil.Process(proc.pid)
        family = [root] + root.children(recursive=True)
    except psutil.NoSuchProcess:
        return
    for p in family:
        try:
            p.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(family, timeout=20)
    for p in alive:
        p.kill()
    psutil.wait_procs(alive, timeout=10)


@pytest.mark.slow
def test_submit_runs_the_config_on_the_cluster(ray_head, tmp_path):
    address, env, _ = ray_head
    data = tmp_path / "data"
    write_demo_data(data, n=10, width=128, height=96, visibility=False)
    out = tmp_path / "out"
    cfg = tmp_path / "run.yaml"
    raw = demo_config(data, out)
    raw["ray"] = {"rows_per_block": 4}
    cfg.write_text(yaml.safe_dump(raw))
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "submit", str(cfg), "--address", address],
        cwd=tmp_path,  # not the repo: the job must not depend on the caller's directory
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "SUCCEEDED" in proc.stdout and "lifted 10 scene(s), 0 failed" in proc.stdout
    ids = {json.loads(x)["image_id"] for x in (data / "frames.jsonl").read_text().splitlines()}
    assert CommitLog(open_root(str(out))).load().done == ids


@pytest.mark.slow
def test_run_with_address_and_relative_paths(ray_head, tmp_path):
    """`lift3d run --address` to a cluster started in another folder, with the config's paths
    relative: the workers resolved them against their own working directory (every image was a
    missing file, and the failure records went to a second `out/` under the head's folder)."""
    _, env, gcs = ray_head
    write_demo_data(tmp_path / "data", n=4, width=96, height=72, visibility=False)
    raw = demo_config(Path("data"), Path("out"))
    assert raw["source"]["path"] == "data/frames.jsonl" and raw["output"] == "out"
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(raw))
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "run", "run.yaml", "--address", gcs, "--no-progress"],
        cwd=tmp_path,
        env=dict(env, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "lifted 4 scene(s), 0 failed" in proc.stdout
    ids = {json.loads(x)["image_id"] for x in (tmp_path / "data" / "frames.jsonl").read_text().splitlines()}
    assert CommitLog(open_root(str(tmp_path / "out"))).load().done == ids
    run_json = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run_json["config"]["source"]["path"] == str(tmp_path / "data" / "frames.jsonl")
