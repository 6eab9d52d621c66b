"""`lift3d submit`'s waiting when the job's log stream breaks (a dashboard restart, a proxy that
closes the websocket): it goes on polling the job's status. A stand-in for the Jobs client, since a
broken websocket cannot be made on demand with a real cluster; the streaming itself is tested on
a real `ray start --head` in tests/integration/test_submit.py."""

import os

import pytest
from ray.job_submission import JobStatus

from pipeline import submit


class BrokenStreamClient:
    def __init__(self, statuses):
        self.statuses = list(statuses)

    async def tail_job_logs(self, job_id):
        yield "lifting 3/10\n"
        raise RuntimeError("Connection closed unexpectedly")

    def get_job_status(self, job_id):
        return self.statuses.pop(0) if len(self.statuses) > 1 else self.statuses[0]


def test_a_broken_log_stream_falls_back_to_the_status(monkeypatch):
    monkeypatch.setattr(submit, "POLL_S", 0.01)
    lines = []
    client = BrokenStreamClient([JobStatus.RUNNING, JobStatus.RUNNING, JobStatus.SUCCEEDED])
    assert submit.wait_for_job(client, "raysubmit_1", "follow it", None, lines.append) == "SUCCEEDED"
    assert lines[0] == "lifting 3/10"
    assert lines[1].startswith("(the job's log stream ended: RuntimeError: Connection closed unexpectedly")


def test_the_timeout_holds_after_a_broken_stream(monkeypatch):
    monkeypatch.setattr(submit, "POLL_S", 0.01)
    lines = []
    client = BrokenStreamClient([JobStatus.RUNNING])
    assert submit.wait_for_job(client, "raysubmit_1", "follow it with X", 0.2, lines.append) == "RUNNING"
    assert lines[-1] == "still RUNNING after 0s; follow it with X"


def test_submit_notes_what_the_cluster_will_not_have(monkeypatch):
    """Before the job goes: local paths live on the cluster's disks; this shell's AWS variables do not
    reach the job unless passed with --env; storage_options credentials travel in its package."""
    from pipeline.config import RunConfig
    from pipeline.submit import notes

    raw = {
        "source": {"type": "folder", "path": "s3://b/photos"},
        "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": {"backend": "fake"}},
        "output": "s3://b/out",
    }
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    monkeypatch.delenv("AWS_SESSION_TOKEN", raising=False)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "k")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "s")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://minio:9000")
    (aws,) = notes(RunConfig.model_validate(raw), {"AWS_ACCESS_KEY_ID": "k"})
    assert aws.startswith("note: AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL set in this shell do not reach the job")
    assert "--env AWS_SECRET_ACCESS_KEY --env AWS_ENDPOINT_URL" in aws
    passed = {n: "x" for n in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_ENDPOINT_URL")}
    assert notes(RunConfig.model_validate(raw), passed) == []
    local = dict(raw, output="out/x", storage_options={"key": "k", "secret": "s"})
    lines = notes(RunConfig.model_validate(local), passed)
    assert lines[0].startswith(f"note: output {os.path.abspath('out/x')}: local, so the job reads and writes it")
    assert lines[1].startswith("note: the credentials in storage_options travel in the job's package")


def test_an_http_server_that_is_not_ray_is_one_line(tmp_path):
    """`lift3d submit --address http://HOST:PORT` of a server that is not Ray's dashboard (an S3 endpoint
    given by mistake) ended in a traceback from the Jobs SDK's version check (QA): now a ConnectionError,
    which the command prints as one line, exit 1."""
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    import yaml
    from typer.testing import CliRunner

    from pipeline.cli import app
    from pipeline.demo import demo_config
    from pipeline.submit import connect

    class NotRay(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 — http.server's name
            self.send_error(404)

        def log_message(self, *_a):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), NotRay)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    address = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        with pytest.raises(ConnectionError, match="answered, but not as a Ray dashboard with the Jobs API"):
            connect(address)
        cfg = tmp_path / "run.yaml"
        cfg.write_text(yaml.safe_dump(demo_config(tmp_path, "s3://b/out")))
        res = CliRunner().invoke(app, ["submit", str(cfg), "--address", address])
        assert res.exit_code == 1 and "Traceback" not in res.output, res.output
        assert res.output.strip().splitlines()[-1].startswith(f"{address} answered, but not as")  # no class name
    finally:
        server.shutdown()


def test_a_head_whose_job_agent_never_starts_is_one_line(monkeypatch, tmp_path):
    """A head whose dashboard agent could not bind its port answers 'No available agent' for ever; submit
    waited AGENT_WAIT_S, then ended in a traceback (QA). Now a ConnectionError naming the agent's log."""
    from pipeline.config import RunConfig
    from pipeline.demo import demo_config

    class NoAgent:
        def submit_job(self, **_kw):
            raise RuntimeError("Request failed with status code 500: No available agent to submit job.")

    monkeypatch.setattr(submit, "connect", lambda address: NoAgent())
    monkeypatch.setattr(submit, "AGENT_WAIT_S", 0)
    cfg = RunConfig.model_validate(demo_config(tmp_path, "s3://b/out"))
    with pytest.raises(ConnectionError, match="has no job agent after 0 s.*dashboard_agent.log.*listen-port"):
        submit.submit(cfg, "http://head:8265", wait=False)


def test_a_job_that_died_importing_lift3d_s_packages_gets_a_hint():
    """A head started as `.venv/bin/ray start` from a shell without the venv runs jobs with the system's
    python: every job died with `No module named 'typer'`, and nothing said why (QA)."""
    log = (
        "Running entrypoint for job raysubmit_x: python -m pipeline.cli run run.yaml --no-progress\n"
        "Traceback (most recent call last):\n"
        '  File "/tmp/ray/session/runtime_resources/working_dir_files/_ray_pkg/pipeline/cli.py", line 16\n'
        "    import typer\n"
        "ModuleNotFoundError: No module named 'typer'\n"
    )
    hint = submit.missing_module_hint(log)
    assert hint.startswith("hint: the job's python has no module 'typer'") and "ray start --head" in hint
    assert submit.missing_module_hint("lifted 0 scene(s), 4 failed\n") is None
    worker = "(MapWorker(DepthStage) pid=4242) ModuleNotFoundError: No module named 'geocalib'\n"
    assert submit.missing_module_hint(worker) is None  # a worker's, forwarded: not the driver's python


def test_a_cluster_gone_while_its_job_ran_is_one_line_saying_how_to_go_on(monkeypatch, tmp_path):
    """`ray stop` on the head while submit waited ended it with a bare `ConnectionError: HTTPConnectionPool
    (...)` (QA): the status calls after the log stream were not guarded."""
    import requests

    from pipeline.config import RunConfig
    from pipeline.demo import demo_config

    class GoneMidJob:
        def submit_job(self, **_kw):
            return "raysubmit_9"

        async def tail_job_logs(self, job_id):
            yield "lifting 3/10\n"

        def get_job_status(self, job_id):
            raise requests.exceptions.ConnectionError("HTTPConnectionPool(host='head', port=8265): refused")

    monkeypatch.setattr(submit, "connect", lambda address: GoneMidJob())
    cfg = RunConfig.model_validate(demo_config(tmp_path, "s3://b/out"))
    with pytest.raises(ConnectionError) as e:
        submit.submit(cfg, "http://head:8265", echo=lambda _line: None)
    assert str(e.value).startswith("lost the cluster at http://head:8265 while waiting for job raysubmit_9")
    assert "`lift3d status s3://b/out` counts it, and `lift3d submit` of the same config resumes" in str(e.value)


def test_a_head_without_python_gets_a_hint_and_a_failure_code_of_lift3d_s():
    """A head started outside the venv from a shell with no `python` failed every job with
    `/bin/sh: 1: python: not found`, and submit exited 127, no code `lift3d --help` lists (QA)."""
    hint = submit.missing_module_hint("Running entrypoint ...\n/bin/sh: 1: python: not found\n")
    assert hint.startswith("hint: the head's shell has no `python`") and "ray start --head" in hint

    class Info:
        def __init__(self, code):
            self.driver_exit_code = code

    class Ended:
        def __init__(self, code):
            self.code = code

        def get_job_info(self, job_id):
            return Info(self.code)

    assert [submit.exit_code(Ended(c), "j", "FAILED") for c in (127, 2, 130, 3, 1, 0, None)] == [1, 2, 130, 3, 1, 1, 1]
