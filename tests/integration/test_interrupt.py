"""Stopping `lift3d run` with Ctrl-C (SIGINT), SIGTERM or SIGHUP: a one-line message that says how to
resume, exit code 130, no tracebacks from Ray's threads, the stop journaled, and a rerun that
finishes the job."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from pipeline.demo import demo_config, write_demo_data

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def config(tmp_path) -> Path:
    write_demo_data(tmp_path / "data", n=12, width=96, height=72, visibility=False)
    raw = demo_config(tmp_path / "data", tmp_path / "out")
    raw["ray"]["rows_per_block"] = 2
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 0.5  # 1 s a write task: time to stop it
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def _start(config: Path, hup=signal.SIG_DFL, intr=signal.SIG_DFL) -> subprocess.Popen:
    """hup, intr: SIGHUP's and SIGINT's dispositions in the run (SIG_IGN: as under nohup, as a script's
    background job)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", str(config), "--no-progress"],  # what `lift3d` runs
        cwd=config.parent,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # A shell starts background jobs with SIGINT ignored; Python then never raises KeyboardInterrupt.
        preexec_fn=lambda: (signal.signal(signal.SIGINT, intr), signal.signal(signal.SIGHUP, hup)),
    )


def _stop_after_first_commit(proc: subprocess.Popen, out: Path, sig: int) -> tuple[int, str]:
    # 9-26 s here; a loaded CI machine took over 90 s twice (its suite ran 21 min against 10 here)
    deadline = time.time() + 300
    while not list((out / "_commits").glob("*.parquet")):
        if proc.poll() is not None:
            pytest.fail(f"the run ended before its first commit:\n{proc.communicate()[0]}")
        if time.time() > deadline:
            proc.kill()  # not left running beside the next test, as it was
            pytest.fail(f"no commit within 300 s; the run printed:\n{proc.communicate(timeout=30)[0]}")
        time.sleep(0.2)
    proc.send_signal(sig)
    output, _ = proc.communicate(timeout=120)
    return proc.returncode, output


@pytest.mark.parametrize(
    "sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=["ctrl-c", "sigterm", "sighup-terminal-closed"]
)
def test_a_stopped_run_says_how_to_resume_and_resumes(config, sig):
    out = config.parent / "out"
    rc, output = _stop_after_first_commit(_start(config), out, sig)
    assert rc == 130, output
    assert "interrupted after" in output and "run the same command again to resume" in output
    assert "Traceback" not in output and "RaySystemError" not in output, output
    runs = [json.loads(p.read_text()) for p in sorted((out / "_runs").glob("*.json"))]
    assert [r["outcome"] for r in runs] == ["interrupted"]
    # What the run says and journals is what its write tasks committed, those that finished while Ray
    # stopped included (the driver had stopped counting: "2 lifted", status "done 4", QA).
    (journal,) = sorted((out / "_runs").glob("*.json"))
    mine = _records_written_by(out, f"_runs/{journal.name}")
    assert runs[0]["ok"] + runs[0]["failed"] == mine > 0, (runs[0], mine)
    said = output.split("in this run so far")[0].split(":")[-1].strip()  # "4 lifted and 0 failed"
    late = [line for line in output.splitlines() if line.startswith("while Ray stopped, ")]
    assert (late and f"this run lifted {runs[0]['ok']} and failed" in late[0]) or (
        f"{runs[0]['ok']} lifted and {runs[0]['failed']} failed" == said
    ), output
    if sig != signal.SIGINT:
        return  # resuming is the same after any stop; once is enough

    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "run", str(config), "--no-progress"],
        cwd=config.parent,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "already done" in done.stdout and "0 failed" in done.stdout
    assert "execution finished" not in done.stderr, done.stderr  # Ray Data's INFO line above lift3d's summary
    runs = [json.loads(p.read_text()) for p in sorted((out / "_runs").glob("*.json"))]
    assert [r["outcome"] for r in runs] == ["interrupted", "finished"]
    committed = set()
    for p in (out / "_commits").glob("*.parquet"):
        committed |= set(pq.read_table(p, columns=["image_id"])["image_id"].to_pylist())
    assert len(committed) == 12


def _records_written_by(out: Path, writer: str) -> int:
    """How many image records the commit markers under out/_commits name `writer` (a run's journal) for."""
    n = 0
    for p in (out / "_commits").glob("*.parquet"):
        meta = pq.read_schema(p).metadata or {}
        if meta.get(b"lift3d_writer") == writer.encode():
            n += pq.read_metadata(p).num_rows
    return n


def test_a_run_under_nohup_goes_on_through_a_sighup(config):
    """SIGHUP stops a run as SIGTERM does (a closed terminal: it ended with 129, no end journaled, Ray's
    processes orphaned), unless it is ignored, as nohup has it: then the run goes on to the end."""
    out = config.parent / "out"
    rc, output = _stop_after_first_commit(_start(config, hup=signal.SIG_IGN), out, signal.SIGHUP)
    assert rc == 0 and "interrupted" not in output, output
    runs = [json.loads(p.read_text()) for p in sorted((out / "_runs").glob("*.json"))]
    assert [(r["outcome"], r["ok"]) for r in runs] == [("finished", 12)]


def test_a_background_job_started_with_sigint_ignored_keeps_ignoring_it(config):
    """A script's `lift3d run ... &` starts with SIGINT ignored: a SIGINT in its first seconds did nothing
    and a later one stopped it (QA). It is ignored throughout, as SIGHUP under nohup; SIGTERM stops it."""
    proc = _start(config, intr=signal.SIG_IGN)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)  # while it starts
    code, output = _stop_after_first_commit(proc, config.parent / "out", signal.SIGINT)
    assert code == 0 and "lifted 12 scene(s), 0 failed" in output, output
    assert "interrupted" not in output and "a second signal" not in output, output


@pytest.mark.parametrize("delay_s", [0.5, 1.5, 3.0, 4.5])
def test_ctrl_c_at_any_moment_of_the_start_ends_cleanly(config, delay_s):
    """Ctrl-C while lift3d imports, the run plans, or Ray starts its processes: exit 130 with one
    line and no traceback, never a hang (raised wherever it landed, one swallowed inside logging's
    fork handlers left a lock held and the run waited out its 30-minute stall timeout)."""
    proc = _start(config)
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    try:
        output, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"still running 60 s after Ctrl-C at {delay_s} s: {proc.communicate()[0][-2000:]}")
    assert proc.returncode == 130, output
    assert "Traceback" not in output, output
    assert "interrupted" in output


def test_a_pipeline_folder_in_the_working_directory_does_not_shadow_the_workers_code(config, tmp_path):
    """Ray put the driver's working directory first on the workers' sys.path: run from a folder
    holding another `pipeline/` (another checkout, a project's own), the workers imported that one
    while the driver ran lift3d's (ActorDiedError ... ImportError, or mixed versions)."""
    shadow = tmp_path / "elsewhere"
    for pkg in ("pipeline", "operators"):
        (shadow / pkg).mkdir(parents=True)
        (shadow / pkg / "__init__.py").write_text(f'raise ImportError("a {pkg} package that is not lift3d")\n')
    lift3d = Path(sys.executable).with_name("lift3d")  # the console script: the driver imports lift3d's
    done = subprocess.run(
        [str(lift3d), "run", str(config), "--no-progress"],
        cwd=shadow,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "lifted 12 scene(s), 0 failed" in done.stdout
