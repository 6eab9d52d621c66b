"""Stopping `lift3d run` from a terminal's whole process group, and signals after its last line: the
second half of test_interrupt.py, a file of its own so that two pytest-xdist workers share them."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from pipeline.demo import demo_config, write_demo_data
from tests.integration.test_interrupt import REPO, _start


def _start_as_a_terminal_job(config) -> subprocess.Popen:
    """`lift3d run CONFIG` in a session and process group of its own, SIGINT at its default: as a
    terminal's foreground job, whose whole group a Ctrl-C or a hangup signals."""
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", str(config), "--no-progress"],
        cwd=config.parent,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


@pytest.mark.parametrize("attempt", [1, 2, 3])
def test_ctrl_c_typed_in_a_terminal_reaches_the_whole_group_and_still_ends_cleanly(tmp_path, attempt):
    """A terminal's Ctrl-C signals the driver's whole process group, Ray's processes included. With
    a model stage's actors running, about every other such stop ended with exit 1 and only Ray's
    "The core worker has already been shutdown" (QA): Ray Data's executor thread called into Ray
    after the shutdown. Three tries, as that was a race."""
    write_demo_data(tmp_path / "data", n=12, width=64, height=48, visibility=False)
    raw = demo_config(tmp_path / "data", tmp_path / "out")
    raw["ray"]["rows_per_block"] = 2
    raw["stages"]["relative_depth"] = None
    raw["stages"]["metric_depth"] = {  # an actor pool, as model stages run
        "backend": "crashtest",
        "batch_size": 2,
        "resources": {"num_cpus": 0.5, "concurrency": 1},
    }
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(raw))
    proc = _start_as_a_terminal_job(tmp_path / "run.yaml")
    deadline = time.time() + 300  # generous: a loaded CI machine took over 90 s for a first commit
    while not list((tmp_path / "out" / "_commits").glob("*.parquet")):
        assert proc.poll() is None, proc.communicate()[0]
        assert time.time() < deadline, "no commit within 300 s"
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, output
    assert "interrupted after" in output and "core worker has already been shutdown" not in output, output


@pytest.mark.parametrize("second", [False, True], ids=["one-sigterm", "two-sigterms"])
def test_a_signal_after_the_last_line_does_not_change_how_the_run_ended(tmp_path, second):
    """The run finished and said so; Ray's shutdown still takes a second or more. A SIGTERM then (left to
    an atexit hook under Ray's own handler) printed a traceback and ended with 1, 0 or 143 by chance (QA).
    Now the first signal gets a line, the shutdown goes on and the exit code is the run's (0); a second
    ends the process at once, with the run's code or, in the part of Ray's shutdown after its core
    worker put the OS default back, by the signal itself."""
    write_demo_data(tmp_path / "data", n=2, width=64, height=48, visibility=False)
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(demo_config(tmp_path / "data", tmp_path / "out")))
    proc = _start(path)
    lines = []
    for line in proc.stdout:  # the summary comes before the shutdown starts
        lines.append(line)
        if line.startswith("lifted "):
            break
    assert lines and lines[-1].startswith("lifted 2 scene(s)"), "".join(lines)
    proc.send_signal(signal.SIGTERM)
    if second:
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        t = time.time()
    rest, _ = proc.communicate(timeout=60)
    output = "".join(lines) + rest
    assert proc.returncode in ((0, -signal.SIGTERM) if second else (0,)), output
    if second:
        assert time.time() - t < 5, "the second signal did not end the process at once"
    assert "the run has ended; stopping Ray (a second signal quits at once)" in output
    assert "Traceback" not in output and "Exception ignored" not in output, output
    runs = [json.loads(p.read_text()) for p in sorted((tmp_path / "out" / "_runs").glob("*.json"))]
    assert [r["outcome"] for r in runs] == ["finished"]


def _session_processes(sid: int) -> list[str]:
    import psutil

    found = []
    for p in psutil.process_iter(["name"]):
        try:
            if os.getsid(p.pid) == sid:
                found.append(p.info["name"])
        except (ProcessLookupError, PermissionError):
            pass
    return found


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["sigterm", "sighup"])
def test_a_signal_to_the_whole_group_while_ray_starts_stops_the_run_cleanly(tmp_path, sig):
    """A closed terminal (SIGHUP) or a supervisor stopping the job's process group (SIGTERM) reached
    Ray's GCS and raylet too: a signal while Ray started or before the first commit left the driver
    without its GCS (QA: a 60 s hang ending in "Failed to connect to GCS", exit 1, no end journaled;
    or "Failed to start GCS", exit 3 as a bug). Ray's processes are in a group of their own: the run
    stops as for a signal to its pid, and leaves nothing behind."""
    import psutil

    write_demo_data(tmp_path / "data", n=4, width=64, height=48, visibility=False)
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(demo_config(tmp_path / "data", tmp_path / "out")))
    proc = _start_as_a_terminal_job(tmp_path / "run.yaml")
    deadline = time.time() + 300  # generous: a loaded CI machine took over 90 s for a first commit
    while "gcs_server" not in {c.name() for c in psutil.Process(proc.pid).children(recursive=True)}:
        assert proc.poll() is None, proc.communicate()[0]
        assert time.time() < deadline, "Ray's GCS did not start within 300 s"
        time.sleep(0.05)
    os.killpg(proc.pid, sig)
    output, _ = proc.communicate(timeout=90)
    assert proc.returncode == 130, output
    assert "interrupted after" in output and "GCS" not in output, output
    runs = [json.loads(p.read_text()) for p in sorted((tmp_path / "out" / "_runs").glob("*.json"))]
    assert [r["outcome"] for r in runs] == ["interrupted"]
    time.sleep(1)
    assert _session_processes(proc.pid) == [], "Ray's processes outlived the run"
