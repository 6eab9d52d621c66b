"""A private Ray whose start fails leaves nothing of it running."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_AUTH_MODE": "disabled"}

# In a process of its own (a test worker may hold a Ray already): ray.init really starts Ray's
# processes (GCS, raylet, its agents and a worker), then fails as Ray's own start does when the
# raylet does not register in time. init_ray must turn that into RayStartError and stop them all.
SCRIPT = textwrap.dedent(
    """
    import json, sys
    import ray
    from pipeline import runner

    real = ray.init
    seen = {}

    def init_then_time_out(**kw):
        real(**kw)
        seen["pids"] = [p.pid for p in __import__("psutil").Process().children(recursive=True)]
        raise Exception("The current node timed out during startup. This could happen because ...")

    ray.init = init_then_time_out
    # A start that failed has no node for ray.shutdown to stop (it would stop this one): the processes
    # must go by what init_ray recorded of them, not by Ray's own shutdown.
    ray.shutdown = lambda *a, **k: None
    from pathlib import Path
    from pipeline.demo import demo_config
    raw = demo_config(Path("data"), Path("out"))
    raw["ray"] = {"num_cpus": 1}
    cfg = runner.RunConfig.model_validate(raw)
    try:
        runner.init_ray(cfg)
    except runner.RayStartError as e:
        print(json.dumps({"error": str(e), "pids": seen["pids"]}))
        sys.stdout.flush()
    import time
    time.sleep(30)  # the driver lives on: what Ray started must be gone without its exit
    """
)


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def test_a_failed_ray_start_stops_every_process_it_started(tmp_path):
    """QA: a start that timed out (under `ulimit -v`) left the raylet's ray::DashboardAgent and
    RuntimeEnvAgent running after lift3d had exited. The processes Ray started are stopped, their
    process groups and descendants with them (workers lead groups of their own), before the error is
    reported, whatever ray.shutdown does."""
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT],
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()[-3000:] if proc.poll() is not None else "no output"
        doc = json.loads(line)
        assert doc["error"].startswith("Ray could not start on this machine (Exception: The current node timed out")
        assert len(doc["pids"]) >= 3  # GCS, raylet and the agents at least were running
        deadline = time.time() + 10
        while time.time() < deadline and any(_alive(p) for p in doc["pids"]):
            time.sleep(0.2)
        left = [p for p in doc["pids"] if _alive(p)]
        assert not left, [psutil.Process(p).cmdline()[:2] for p in left]
        assert proc.poll() is None  # and the driver itself is still there: nothing died with it
    finally:
        proc.kill()
        proc.wait(30)


UNDER_A_LIMIT = textwrap.dedent(
    """
    import ray
    from pathlib import Path
    from pipeline import runner
    from pipeline.demo import demo_config

    raw = demo_config(Path("data"), Path("out"))
    raw["ray"] = {"num_cpus": 1}
    runner.init_ray(runner.RunConfig.model_validate(raw))

    @ray.remote
    def plus_one(x):
        return x + 1

    asked = runner.object_store_bytes()
    print("ran", ray.get(plus_one.remote(1)), asked, ray.cluster_resources()["object_store_memory"], flush=True)
    ray.shutdown()
    """
)


def test_a_private_ray_starts_under_a_virtual_memory_limit(tmp_path):
    """QA: under `ulimit -v 8000000` Ray's default object store (30 % of the machine's memory, mapped whole by
    every Ray process) crashed its workers, and ray.init waited for ever in C++, where no Ctrl-C reaches
    Python. Under a limit the store is a quarter of it at most (runner.object_store_bytes): Ray starts and
    runs a task."""
    import resource

    _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = 8_192_000_000 if hard == resource.RLIM_INFINITY else min(8_192_000_000, hard)

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))

    res = subprocess.run(
        [sys.executable, "-c", UNDER_A_LIMIT],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=180,
        preexec_fn=limited,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    ran = [ln.split() for ln in res.stdout.splitlines() if ln.startswith("ran ")]
    assert ran and ran[0][1] == "2", res.stdout
    asked, got = int(ran[0][2]), float(ran[0][3])
    assert asked <= limit / 4 and got == asked  # the store init_ray asked for, whatever this machine's memory


def test_the_object_store_follows_the_limit_not_past_ray_s_own_default(monkeypatch):
    """No limit: Ray's own default (None). A limit: a quarter of it, never above what Ray would give the node
    (runner._ray_default_store, Ray's rule on the memory it counts available) nor below Ray's 75 MiB minimum."""
    import resource

    from pipeline import runner

    def limit(soft):
        monkeypatch.setattr(resource, "getrlimit", lambda _r: (soft, resource.RLIM_INFINITY))

    monkeypatch.setattr(runner, "_ray_default_store", lambda: 5 * 1024**3)
    limit(resource.RLIM_INFINITY)
    assert runner.object_store_bytes() is None
    limit(8 * 1024**3)
    assert runner.object_store_bytes() == 2 * 1024**3
    limit(10**15)  # a limit far above the machine: Ray's default
    assert runner.object_store_bytes() == 5 * 1024**3
    limit(100 * 1024**2)
    assert runner.object_store_bytes() == 75 * 1024**2  # Ray's minimum
    monkeypatch.undo()
    from ray._private.utils import estimate_available_memory, resolve_object_store_memory

    assert runner._ray_default_store() == pytest.approx(
        resolve_object_store_memory(estimate_available_memory()), rel=0.05
    )
