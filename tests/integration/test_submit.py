"""`lift3d submit` against a real `ray start --head` cluster on 127.0.0.1."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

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


@pytest.fixture
def ray_head(tmp_path):
    ray_bin = Path(sys.executable).with_name("ray")
    # As a user who activated the venv before `ray start`: job drivers run its `python`.
    path = f"{ray_bin.parent}{os.pathsep}{os.environ.get('PATH', '')}"
    env = dict(os.environ, PATH=path, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_AUTH_MODE="disabled")
    gcs, dash = _free_port(), _free_port()
    temp = Path("/tmp") / f"ray_head_{os.getpid()}"
    cmd = [
        str(ray_bin), "start", "--head", "--num-cpus=2", "--node-ip-address=127.0.0.1",
        f"--port={gcs}", "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}",
        "--disable-usage-stats", f"--temp-dir={temp}",
    ]  # fmt: skip
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=120)
    try:
        yield f"http://127.0.0.1:{dash}", env
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True, timeout=120)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.slow
def test_submit_runs_the_config_on_the_cluster(ray_head, tmp_path):
    address, env = ray_head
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
