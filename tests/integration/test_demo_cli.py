"""`lift3d demo` end to end through the command (the first thing a new user runs)."""

import os
import signal
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from pipeline.cli import app

REPO = Path(__file__).resolve().parents[2]


def test_demo_lifts_reports_and_says_what_to_do_next(ray_local, tmp_path):
    res = CliRunner().invoke(app, ["demo", "--n", "4", "--out", str(tmp_path / "d")])
    assert res.exit_code == 0, res.output
    assert "lifted 4 scene(s), 0 failed" in res.output
    assert "objects seen whole: median" in res.output and "camera height error: median 0 mm" in res.output
    table = res.output.split("  seen whole\n", 1)[1].split("\n\n")[0].splitlines()
    shown = [line for line in table if line.rstrip().endswith(("yes", "no"))]
    total = int(res.output.split("all ", 1)[1].split(" objects")[0])
    assert len(shown) == min(total, 12)
    if total > 12:  # the table is cut, and says so
        assert f"... {total - 12} more objects (the first 12 of {total} are shown)" in res.output
    for hint in ("lift3d status", "lift3d report", "lift3d splits", "lift3d export"):
        assert hint in res.output
    # The splits command it prints works on its scenes (QA: `--val 0.1` held none of 8 demo scenes out).
    splits = res.output.split("`lift3d splits ", 1)[1].split("`", 1)[0].split()
    done = CliRunner().invoke(app, ["splits", *splits])
    assert done.exit_code == 0, done.output
    if "--val" in splits:
        assert (tmp_path / "d" / "lifted" / "splits" / "val.json").is_file()


def test_the_demo_s_splits_hint_holds_some_scenes_out_for_its_usual_sizes():
    from pipeline.demo import split_fraction
    from pipeline.splits import held_out

    for n in (8, 16, 100):  # `make demo` lifts 8
        ids = [f"demo/scene_{k:04d}" for k in range(n)]  # write_demo_data's ids
        val = split_fraction(ids)
        assert val is not None and 0 < sum(held_out(i, val) for i in ids) < n
    assert split_fraction(["demo/scene_0000"]) is None  # one scene: no split


def _demo(out, n: int):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline", "demo", "--n", str(n), "--out", str(out)],  # what `lift3d` runs
        cwd=out.parent,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as under a terminal
    )


def _lines_until(proc, prefix: str) -> list[str]:
    """The process's output lines up to the first that starts with prefix (all of them if none does)."""
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith(prefix):
            break
    return lines


def test_a_ctrl_c_during_the_demo_ends_in_one_line(tmp_path):
    """QA: a Ctrl-C while the demo lifted printed ~70 lines of Ray's threads' tracebacks (it called the
    runner without `run`'s handling) and a signal after its summary line was left to an atexit hook."""
    proc = _demo(tmp_path / "d", 40)
    lines = _lines_until(proc, "lifting:")  # the progress line comes once the dataset runs
    proc.send_signal(signal.SIGINT)
    output = "".join(lines) + proc.communicate(timeout=60)[0]
    assert proc.returncode == 130, output
    assert "Traceback" not in output and "RaySystemError" not in output, output
    assert "interrupted after" in output and f"`lift3d demo --out {tmp_path / 'd'}` again starts it over" in output


def test_a_signal_after_the_demo_s_summary_line_is_held(tmp_path):
    proc = _demo(tmp_path / "d", 2)
    lines = _lines_until(proc, "lifted ")
    proc.send_signal(signal.SIGTERM)
    output = "".join(lines) + proc.communicate(timeout=60)[0]
    assert proc.returncode == 0, output
    assert "the run has ended; stopping Ray (a second signal quits at once)" in output
    assert "Traceback" not in output and "object heights, lifted vs true" in output, output
