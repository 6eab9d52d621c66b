"""`lift3d submit` against a real `ray start --head` cluster on 127.0.0.1."""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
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
    temp = Path("/tmp") / f"ray_head_{os.getpid()}"
    log = head_cwd / "ray_start.log"
    # The free ports are picked before `ray start` binds them, so another process on a busy machine
    # can take one in between and `ray start` exits 1: start again on fresh ports, a few times.
    for attempt in range(3):
        head, address, gcs = _start_head(ray_bin, head_cwd, env, temp, log)
        try:
            _wait_for_jobs_api(address, head)
            break
        except RuntimeError:
            _kill_tree(head)
            shutil.rmtree(temp, ignore_errors=True)
            if attempt == 2:
                raise RuntimeError(f"ray start exited 3 times; its last output:\n{log.read_text()[-3000:]}") from None
    try:
        yield address, env, gcs
    finally:
        _kill_tree(head)
        shutil.rmtree(temp, ignore_errors=True)


def _start_head(ray_bin: Path, cwd: Path, env: dict, temp: Path, log: Path) -> tuple[subprocess.Popen, str, str]:
    """A `ray start --head --block` on fresh free ports: (process, dashboard URL, GCS address)."""
    gcs, dash = _free_port(), _free_port()
    cmd = [
        str(ray_bin), "start", "--head", "--num-cpus=2", "--node-ip-address=127.0.0.1",
        f"--port={gcs}", "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
        "--disable-usage-stats", f"--temp-dir={temp}", "--block",
        # its own agent and client ports: the test session's local Ray already holds the defaults
        f"--dashboard-agent-listen-port={_free_port()}", f"--dashboard-agent-grpc-port={_free_port()}",
        f"--metrics-export-port={_free_port()}", f"--runtime-env-agent-port={_free_port()}",
        f"--ray-client-server-port={_free_port()}",
    ]  # fmt: skip
    # --block keeps `ray start` in the foreground as the parent of this cluster's processes, so
    # the fixture can stop exactly this cluster (`ray stop` would stop every Ray on the machine,
    # the test session's own included).
    with log.open("wb") as out:
        head = subprocess.Popen(cmd, cwd=cwd, env=env, start_new_session=True, stdout=out, stderr=subprocess.STDOUT)
    return head, f"http://127.0.0.1:{dash}", f"127.0.0.1:{gcs}"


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
    # Some of the cluster's processes outlive a SIGTERM by far (the wait ran its whole 20 s at every
    # teardown): whatever is left after a few seconds is killed; the cluster's folder goes next.
    _, alive = psutil.wait_procs(family, timeout=5)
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


def _job_config(tmp_path, n=4, **metric):
    data = tmp_path / "data"
    write_demo_data(data, n=n, width=96, height=72, visibility=False)
    raw = demo_config(data, tmp_path / "out")
    if metric:
        raw["stages"]["metric_depth"] = {"backend": "crashtest", "options": metric}
    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    return cfg, data


@pytest.mark.slow
def test_submit_passes_env_and_streams_the_log(ray_head, tmp_path):
    """--env NAME passes this shell's variable to the job's processes (credentials, an endpoint:
    the job's workers do not inherit the submitter's environment). The log is printed as the job
    runs, ending with the job's own summary line."""
    address, env, _ = ray_head
    cfg, _ = _job_config(tmp_path, depth_m_env="LIFT3D_TEST_DEPTH")
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "submit", str(cfg), "--address", address, "--env", "LIFT3D_TEST_DEPTH"],
        cwd=tmp_path,
        env=dict(env, LIFT3D_TEST_DEPTH="2.0"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "lifted 4 scene(s), 0 failed" in proc.stdout and proc.stdout.rstrip().endswith("SUCCEEDED")
    root = open_root(str(tmp_path / "out"))
    from pipeline.writer import load_scene

    (some,) = [i for i in CommitLog(root).load().done][:1]
    depth = load_scene(root, some)["depth_mm"]
    assert abs(np.mean(depth[depth > 0]) - 2000) < 100  # the crashtest depth came from the variable
    bad = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "submit", str(cfg), "--address", address, "--env", "NOT_SET_HERE_X"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "give NAME=VALUE, or the NAME of a variable set in this shell" in bad.stderr


@pytest.mark.slow
def test_ctrl_c_stops_waiting_not_the_job(ray_head, tmp_path):
    import signal

    from ray.job_submission import JobStatus, JobSubmissionClient

    address, env, _ = ray_head
    cfg, _ = _job_config(tmp_path, n=40)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "submit", str(cfg), "--address", address],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a background shell ignores SIGINT
    )  # fmt: skip
    seen = []
    while not (line := proc.stdout.readline()).startswith("submitted raysubmit_"):  # after Ray's upload lines
        seen.append(line)
        assert line and len(seen) < 50, seen
    job_id = line.split()[1]
    time.sleep(2)
    proc.send_signal(signal.SIGINT)
    rest = proc.stdout.read()
    assert proc.wait(timeout=60) == 130
    assert f"stopped waiting; job {job_id} keeps running on the cluster" in rest
    assert f"ray job stop {job_id} --address {address}" in rest and "Traceback" not in rest
    client = JobSubmissionClient(address)
    assert client.get_job_status(job_id) in (JobStatus.PENDING, JobStatus.RUNNING, JobStatus.SUCCEEDED)
    client.stop_job(job_id)


def test_a_config_the_cluster_refuses_exits_2_and_a_dashboard_address_needs_no_scheme(ray_head, tmp_path):
    """The job's own exit code comes back: a config refused on the cluster (a model path only the
    submitter's checks skip) was exit 1 although --help says 2. The dashboard's address without
    http:// (Ray reads a bare address as the GCS's) hung ~45 s and ended in a traceback (QA)."""
    address, env, _ = ray_head
    cfg, _ = _job_config(tmp_path)
    raw = yaml.safe_load(cfg.read_text())
    raw["stages"]["metric_depth"] = {"backend": "onnx", "model": "./not-here.onnx"}
    raw["output"] = "out"  # relative: the job gets it absolute, and the submitter is told that path
    cfg.write_text(yaml.safe_dump(raw))
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "submit", str(cfg), "--address", address.removeprefix("http://")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out[-3000:]
    assert "stages.metric_depth.model: no such file or folder" in out and ": FAILED" in out
    # what the submitter is told before the job goes: the output is a local path on the cluster's disks
    assert f"note: output {tmp_path / 'out'}" in proc.stderr and "cluster's own disks" in proc.stderr
    assert re.search(rf"submitted raysubmit_\w+ to .*, output {re.escape(str(tmp_path / 'out'))}\)", proc.stdout)
    assert "hint: the job's python" not in out  # it imported lift3d: no missing module
