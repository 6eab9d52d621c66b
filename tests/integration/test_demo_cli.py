"""`lift3d demo` end to end through the command (the first thing a new user runs)."""

from typer.testing import CliRunner

from pipeline.cli import app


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
