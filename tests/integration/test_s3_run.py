"""A run whose source and output root live on a real S3-compatible server (moto, loopback)."""

import json

import s3fs

from pipeline import runner
from pipeline.commits import CommitLog
from pipeline.config import RunConfig
from pipeline.demo import demo_config, write_demo_data
from pipeline.storage import open_root
from pipeline.writer import load_scene
from tests.conftest import s3_options


def test_run_and_resume_with_source_and_output_on_s3(ray_local, s3_endpoint, tmp_path, monkeypatch):
    opts = s3_options(s3_endpoint)
    fs = s3fs.S3FileSystem(**opts)
    fs.mkdir("lift3d-data")
    fs.mkdir("lift3d-out")
    local = tmp_path / "data"
    write_demo_data(local, n=12, width=128, height=96, visibility=False)
    fs.put(str(local) + "/", "lift3d-data/demo/", recursive=True)

    raw = demo_config(local, "s3://lift3d-out/run1")
    raw["source"] = {
        "type": "manifest",
        "path": "s3://lift3d-data/demo/frames.jsonl",
        "categories": "s3://lift3d-data/demo/categories.json",
    }
    raw["storage_options"] = opts
    raw["ray"]["rows_per_block"] = 4
    cfg = RunConfig.model_validate(dict(raw, limit=6))
    first = runner.run(cfg, progress=False)
    assert (first.ok, first.failed) == (6, 0), first.failures

    full = RunConfig.model_validate(raw)
    second = runner.run(full, progress=False)  # resume: the 6 done images are skipped
    assert (second.ok, second.skipped_done) == (6, 6)
    root = open_root("s3://lift3d-out/run1", opts)
    ids = [json.loads(x)["image_id"] for x in (local / "frames.jsonl").read_text().splitlines()]
    assert CommitLog(root).load().done == set(ids)
    scene = load_scene(root, ids[0])
    assert len(scene["coord"]) > 1000 and scene["image_id"] == ids[0] and scene["depth_mm"].shape == (96, 128)
    assert fs.exists("lift3d-out/run1/run.json")
    # The root travels with the dataset: its run.json keeps the endpoint, never the credentials.
    kept = json.loads(fs.cat("lift3d-out/run1/run.json"))["config"]["storage_options"]
    assert kept == {"client_kwargs": {"endpoint_url": s3_endpoint}}
    third = runner.run(full, progress=False)
    assert (third.ok, third.skipped_done) == (0, 12)

    # `lift3d status` of a root whose S3 endpoint is set only in the config: given the config file.
    import yaml
    from typer.testing import CliRunner

    from pipeline.cli import app

    cfg_file = tmp_path / "run.yaml"
    cfg_file.write_text(yaml.safe_dump(raw))
    res = CliRunner().invoke(app, ["status", str(cfg_file), "--json"])
    assert res.exit_code == 0, res.output
    st = json.loads(res.output)
    assert (st["done"], st["failed"], st["remaining"]) == (12, 0, 0)
    shown = CliRunner().invoke(app, ["validate", str(cfg_file)])
    assert shown.exit_code == 0 and '"secret": "***"' in shown.output and '"testing"' not in shown.output
    # The output given with --set (as `lift3d run CONFIG --set output=...` was): status takes it too.
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(dict(raw, output="s3://lift3d-out/not-this-one")))
    res = CliRunner().invoke(app, ["status", str(other), "--set", "output=s3://lift3d-out/run1", "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["done"] == 12, res.output
    assert "--set overrides a config's values" in CliRunner().invoke(app, ["status", "x", "--set", "a=1"]).output

    # A copy of the root on local disk, read where the source's store has no credentials: the root's
    # counts still print, the remaining ones are unknown (QA: status ended with NoCredentialsError).
    fs.get("lift3d-out/run1/", str(tmp_path / "copy"), recursive=True)
    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_CONFIG_FILE", "/dev/null")
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", "/dev/null")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    s3fs.S3FileSystem.clear_instance_cache()
    res = CliRunner().invoke(app, ["status", str(tmp_path / "copy")])
    assert res.exit_code == 0, res.output
    assert "done      12" in res.output and "remaining unknown: the source is unreadable here (NoCredentialsError" in (
        res.output
    )


def test_object_store_errors_are_one_line(s3_endpoint, tmp_path, monkeypatch):
    """No credentials, or wrong ones, end a command with one line naming the cause and where
    credentials and the endpoint come from (botocore's exceptions are not OSError: they escaped as
    100-line tracebacks; s3fs's PermissionError said only 'Forbidden')."""
    import yaml
    from typer.testing import CliRunner

    from pipeline.cli import app

    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_CONFIG_FILE", "/dev/null")
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", "/dev/null")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    raw = demo_config(tmp_path, "s3://lift3d-out/no-creds")
    raw["storage_options"] = {"client_kwargs": {"endpoint_url": s3_endpoint}, "skip_instance_cache": True}
    cfg = tmp_path / "run.yaml"
    cfg.write_text(yaml.safe_dump(raw))
    for cmd in (
        ["status", str(cfg)],
        ["report", str(cfg)],
        ["export", str(cfg), "--format", "ll3da", "--out", str(tmp_path / "x")],
    ):
        res = CliRunner().invoke(app, cmd)
        assert res.exit_code == 1, (cmd, res.output, res.exception)
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("object store error: NoCredentialsError"), (cmd, res.output)
        assert "AWS_ENDPOINT_URL" in lines[0] and "Traceback" not in res.output


def test_an_object_store_gone_during_a_run_ends_with_one_line(tmp_path, monkeypatch):
    """The endpoint dies after the first commit: the write task's botocore error reaches the driver
    inside Ray Data's UserCodeException, whose cause does not survive pickling, and the command ended
    with a 120-260-line traceback (QA) instead of storage_error's line. Exit 1, that line, nothing else."""
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    import yaml
    from moto.server import ThreadedMotoServer

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)  # this test's own: it stops it
    server.start()
    host, port = server.get_host_and_port()
    opts = s3_options(f"http://{host}:{port}")
    fs = s3fs.S3FileSystem(**opts)
    fs.mkdir("gone")
    write_demo_data(tmp_path / "data", n=40, width=64, height=48, visibility=False)
    raw = demo_config(tmp_path / "data", "s3://gone/out")
    raw["storage_options"] = opts
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 0.3  # the run outlasts the server
    raw["ray"] = {"storage_retry_s": 0}  # gone for good: no waiting for it (test_store_outage.py waits)
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(raw))
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", str(tmp_path / "run.yaml"), "--no-progress"],
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(repo)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not fs.glob("gone/out/_commits/*", refresh=True):
            time.sleep(0.2)
    finally:
        server.stop()
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err[-3000:]
    assert err.strip().splitlines() == [err.strip()], err[-3000:]  # one line
    assert err.startswith("object store error: EndpointConnectionError: Could not connect to the endpoint URL")
    assert "committed images are kept, rerun to resume" in err


def test_a_source_whose_images_are_not_on_the_store_is_refused_at_the_start(s3_endpoint, tmp_path):
    """QA: a typo in the images' bucket or prefix recorded every image as "fetch: missing file", one by
    one (the image's own fault stops no run), and the run went through all of them. The first images are
    probed before anything is written; one missing among found ones is the row's own business."""
    import pytest

    from pipeline.sources import SourceError

    opts = s3_options(s3_endpoint)
    fs = s3fs.S3FileSystem(**opts)
    fs.mkdir("lift3d-probe")
    local = tmp_path / "data"
    write_demo_data(local, n=6, width=64, height=48, visibility=False)
    fs.put(str(local) + "/", "lift3d-probe/demo/", recursive=True)
    fs.put(str(local / "frames.jsonl"), "lift3d-probe/typo/frames.jsonl")  # its rows' rgb/... are not beside it
    raw = demo_config(local, "s3://lift3d-probe/out")
    raw["source"] = {"type": "manifest", "path": "s3://lift3d-probe/typo/frames.jsonl"}
    raw["storage_options"] = opts
    with pytest.raises(SourceError) as e:
        runner.plan_input(RunConfig.model_validate(raw), False, False)
    said = str(e.value)
    assert said.startswith("source.path 's3://lift3d-probe/typo/frames.jsonl': its rows' images: none of the first 5")
    assert "s3://lift3d-probe/typo/rgb/scene_0000.png" in said and "a wrong bucket or prefix?" in said
    assert not fs.exists("lift3d-probe/out/run.json")
    # The right prefix, with its first image gone: planned (that row fails by itself in the run).
    fs.rm("lift3d-probe/demo/rgb/scene_0000.png")
    cats = "s3://lift3d-probe/demo/categories.json"
    raw["source"] = {"type": "manifest", "path": "s3://lift3d-probe/demo/frames.jsonl", "categories": cats}
    plan = runner.plan_input(RunConfig.model_validate(raw), False, False)
    assert plan.table.num_rows == 6
