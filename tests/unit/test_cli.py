"""The command line: help, doctor, validate, status errors."""

import json

import yaml
from typer.testing import CliRunner

from pipeline.cli import app

runner = CliRunner()


def test_help_lists_every_command():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for cmd in ("run", "submit", "status", "validate", "doctor", "demo"):
        assert cmd in res.output
    res = runner.invoke(app, ["run", "--help"])
    assert "--retry-failed" in res.output and "--set" in res.output


def test_doctor_reports_that_pipeline_is_ours():
    res = runner.invoke(app, ["doctor"])
    assert res.exit_code == 0, res.output
    assert "import pipeline: ok" in res.output and "backends metric_depth" in res.output
    assert "lifting kernels: ready in" in res.output and "numba cache:" in res.output


def _config(tmp_path, metric_depth: dict):
    cfg = {
        "source": {"type": "folder", "path": "x"},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": metric_depth},
        "output": "o",
    }
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(cfg))
    return f


def test_validate_names_a_typo_and_exits_2(tmp_path):
    f = _config(tmp_path, {"backend": "input", "colum": "d"})
    res = runner.invoke(app, ["validate", str(f)])
    assert res.exit_code == 2
    assert "stages.metric_depth.colum" in res.output and "did you mean 'column'" in res.output


def test_validate_prints_resolved_config_and_hash(tmp_path):
    f = _config(tmp_path, {"backend": "input", "column": "d"})
    res = runner.invoke(app, ["validate", str(f), "--set", "filters.far_m=12"])
    assert res.exit_code == 0
    body, last = res.output.rsplit("\n", 2)[0], res.output.strip().splitlines()[-1]
    assert json.loads(body[: body.rindex("}") + 1])["filters"]["far_m"] == 12
    assert last.startswith("config hash: ")


def test_status_of_a_folder_that_is_no_run(tmp_path):
    res = runner.invoke(app, ["status", str(tmp_path)])
    assert res.exit_code == 2 and "no lift3d run" in res.output
