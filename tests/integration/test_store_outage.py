"""An object store that goes away mid-run and comes back (storage.call_with_retries): the calls wait
for it, up to ray.storage_retry_s, instead of ending a days-long job on the first refused connection.
The store is a real moto server behind a real TCP proxy that refuses connections while down."""

from __future__ import annotations

import errno
import threading
import time
import uuid

import pytest

from tests.conftest import s3_options
from tests.store_proxy import PausableProxy

s3fs = pytest.importorskip("s3fs")


@pytest.fixture
def proxy(s3_endpoint):
    p = PausableProxy(int(s3_endpoint.rsplit(":", 1)[1]))
    yield p
    p.down()


def _fast_fail(endpoint: str) -> dict:
    """s3_options whose clients give up on a refused connection at once (botocore's and s3fs's own
    retries take ~10 s), so the tests time lift3d's retries alone."""
    opts = s3_options(endpoint)
    opts.update(skip_instance_cache=True, config_kwargs={"retries": {"max_attempts": 1}})
    return opts


def _bucket(endpoint: str) -> str:
    name = f"outage-{uuid.uuid4().hex[:10]}"
    s3fs.S3FileSystem(**s3_options(endpoint), skip_instance_cache=True).mkdir(name)
    return name


def _back_after(proxy: PausableProxy, seconds: float) -> threading.Timer:
    t = threading.Timer(seconds, proxy.up)
    t.start()
    return t


def test_transient_errors_are_told_from_the_requests_own_faults():
    from botocore.exceptions import EndpointConnectionError, NoCredentialsError, ReadTimeoutError

    from pipeline.storage import transient_store_error

    assert transient_store_error(EndpointConnectionError(endpoint_url="http://x"))
    assert transient_store_error(ReadTimeoutError(endpoint_url="http://x"))
    assert transient_store_error(OSError(errno.EBUSY, "SlowDown"))  # s3fs's 503
    assert transient_store_error(ConnectionResetError())
    try:  # fsspec's HTTP filesystem: FileNotFoundError(url) from the real failure
        import aiohttp
    except ImportError:
        aiohttp = None
    if aiohttp is not None:
        info = aiohttp.RequestInfo(url="http://x/a", method="GET", headers={}, real_url="http://x/a")
        for status, transient in ((503, True), (429, True), (404, False), (403, False)):
            err = FileNotFoundError("http://x/a")
            err.__cause__ = aiohttp.ClientResponseError(info, (), status=status)
            assert transient_store_error(err) is transient, status
    assert not transient_store_error(FileNotFoundError("no such key"))
    assert not transient_store_error(PermissionError("Forbidden"))
    assert not transient_store_error(FileExistsError("412: a conditional write lost"))
    assert not transient_store_error(NoCredentialsError())
    assert not transient_store_error(OSError(errno.EINVAL, "The specified bucket is not valid."))
    assert not transient_store_error(ValueError("bad"))


def test_root_calls_wait_for_the_store_to_come_back(proxy, s3_endpoint, capfd):
    from pipeline.storage import open_root

    bucket = _bucket(s3_endpoint)
    root = open_root(f"s3://{bucket}/run", _fast_fail(proxy.url), retry_s=60)
    root.write_bytes_atomic("before.txt", b"a")
    proxy.down()
    _back_after(proxy, 3.0)
    t0 = time.monotonic()
    root.write_bytes_atomic("during.txt", b"b")
    assert time.monotonic() - t0 >= 2.5
    assert "retrying in" in capfd.readouterr().err
    # The conditional PUT of a commit marker, a listing and reads, through another outage.
    proxy.down()
    _back_after(proxy, 2.0)
    assert root.write_if_absent("_commits/m.parquet", b"marker") is True
    assert root.write_if_absent("_commits/m.parquet", b"another writer's") is False
    assert root.list() == ["_commits/m.parquet", "before.txt", "during.txt"]
    assert root.read_many(["before.txt", "during.txt"]) == {"before.txt": b"a", "during.txt": b"b"}


def test_a_store_that_stays_away_fails_after_retry_s_and_its_own_faults_at_once(proxy, s3_endpoint):
    from botocore.exceptions import EndpointConnectionError

    from pipeline.storage import open_root

    bucket = _bucket(s3_endpoint)
    root = open_root(f"s3://{bucket}/run", _fast_fail(proxy.url), retry_s=3)
    t0 = time.monotonic()
    with pytest.raises(FileNotFoundError):
        root.read_bytes("no-such-file")  # the request's own fault: not retried
    assert time.monotonic() - t0 < 2
    proxy.down()
    t0 = time.monotonic()
    with pytest.raises(EndpointConnectionError):
        root.write_bytes_atomic("x.txt", b"x")
    assert 3 <= time.monotonic() - t0 < 30
    # A root opened without retry_s (status, export, a run's start): a mistyped endpoint fails at once.
    never = open_root(f"s3://{bucket}/run", _fast_fail(proxy.url))
    t0 = time.monotonic()
    with pytest.raises(EndpointConnectionError):
        never.write_bytes_atomic("x.txt", b"x")
    assert time.monotonic() - t0 < 2


def test_fetch_waits_for_a_source_store_and_a_batch_waits_once(proxy, s3_endpoint):
    import numpy as np

    from pipeline.sources import fetch_batch

    bucket = _bucket(s3_endpoint)
    fs = s3fs.S3FileSystem(**s3_options(s3_endpoint), skip_instance_cache=True)
    fs.pipe_file(f"{bucket}/a.jpg", b"jpeg-a")
    fs.pipe_file(f"{bucket}/b.jpg", b"jpeg-b")

    def batch():
        return {
            "image_id": np.array(["d/a", "d/b"], dtype=object),
            "uri": np.array([f"s3://{bucket}/a.jpg", f"s3://{bucket}/b.jpg"], dtype=object),
            "meta": np.array(["", ""], dtype=object),
            "error": np.array(["", ""], dtype=object),
        }

    proxy.down()
    _back_after(proxy, 3.0)
    out = fetch_batch(batch(), _fast_fail(proxy.url), retry_s=60)
    assert list(out["error"]) == ["", ""] and list(out["image_bytes"]) == [b"jpeg-a", b"jpeg-b"]
    # Away for good: the first read waits retry_s, the batch's next one no more (16 images would
    # otherwise wait 16 times as long); both fail their rows, as an unreadable file does.
    proxy.down()
    t0 = time.monotonic()
    out = fetch_batch(batch(), _fast_fail(proxy.url), retry_s=3)
    assert 3 <= time.monotonic() - t0 < 20
    assert all(
        e.startswith("fetch: unexpected store outage: s3://") and "EndpointConnectionError" in e for e in out["error"]
    )
    from operators.stages.base import is_unexpected

    assert all(is_unexpected(e) for e in out["error"])  # no fault of the images: the run's error streak counts them


class _FlakyHTTP:
    """A real HTTP server on loopback that answers 503 until `up()`, then serves `files`; 404 for others."""

    def __init__(self, files: dict[str, bytes]):
        import http.server

        flaky = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                body = files.get(self.path)
                code = 503 if not flaky.is_up else (200 if body is not None else 404)
                self.send_response(code)
                self.send_header("Content-Length", str(len(body) if code == 200 else 0))
                self.end_headers()
                if code == 200 and self.command == "GET":
                    self.wfile.write(body)

            do_HEAD = do_GET

            def log_message(self, *args):
                pass

        self.is_up = False
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def up(self):
        self.is_up = True

    def close(self):
        self.server.shutdown()
        self.server.server_close()


def test_an_http_source_that_answers_503_or_refuses_is_waited_for_not_missing():
    """QA: fsspec's HTTP filesystem raises every failed request as FileNotFoundError, so a server
    answering 503, or not listening, failed each image at once as `fetch: missing file`: the image's
    own fault, never retried, never counted in the error streak. A 404 still is a missing file."""
    import socket

    import numpy as np

    from operators.stages.base import is_unexpected
    from pipeline.sources import fetch_batch

    srv = _FlakyHTTP({"/a.jpg": b"jpeg-a"})

    def batch(*urls):
        n = len(urls)
        return {
            "image_id": np.array([f"d/{k}" for k in range(n)], dtype=object),
            "uri": np.array(urls, dtype=object),
            "meta": np.array([""] * n, dtype=object),
            "error": np.array([""] * n, dtype=object),
        }

    try:
        _back_after(srv, 2.0)  # 503 for 2 s
        t0 = time.monotonic()
        out = fetch_batch(batch(f"{srv.url}/a.jpg"), {"skip_instance_cache": True}, retry_s=30)
        assert list(out["error"]) == [""] and out["image_bytes"][0] == b"jpeg-a"
        assert time.monotonic() - t0 >= 1.5
        t0 = time.monotonic()
        out = fetch_batch(batch(f"{srv.url}/gone.jpg"), {"skip_instance_cache": True}, retry_s=30)
        assert list(out["error"]) == [f"fetch: missing file {srv.url}/gone.jpg"] and time.monotonic() - t0 < 5
    finally:
        srv.close()
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    out = fetch_batch(batch(f"http://127.0.0.1:{port}/a.jpg"), {"skip_instance_cache": True}, retry_s=2)
    assert 2 <= time.monotonic() - t0 < 20
    (err,) = out["error"]
    assert err.startswith(f"fetch: unexpected store outage: http://127.0.0.1:{port}/a.jpg: ClientConnectorError")
    assert is_unexpected(err)


def test_a_per_image_url_whose_host_does_not_exist_fails_its_image_at_once():
    """A list of per-image URLs has dead links on hosts that no longer exist: each was retried for
    ray.storage_retry_s (300 s by default) and counted in the error streak as a store outage, its host
    a failure kind of its own (QA). No such host (NXDOMAIN) is the image's own fault, like a 404."""
    import socket

    import numpy as np

    from operators.stages.base import is_unexpected
    from pipeline.runner import reason_kind
    from pipeline.sources import fetch_batch

    try:
        socket.getaddrinfo("lift3d-dead-1.invalid", 443)
    except socket.gaierror as e:
        if e.errno != socket.EAI_NONAME:  # no resolver here (EAI_AGAIN): a transient outage, rightly
            pytest.skip(f"this machine's resolver does not answer NXDOMAIN ({e})")
    urls = [f"https://lift3d-dead-{k}.invalid/x.jpg" for k in (1, 2)]
    batch = {
        "image_id": np.array(["d/1", "d/2"], dtype=object),
        "uri": np.array(urls, dtype=object),
        "meta": np.array(["", ""], dtype=object),
        "error": np.array(["", ""], dtype=object),
    }
    t0 = time.monotonic()
    out = fetch_batch(batch, {"skip_instance_cache": True}, retry_s=30)
    assert time.monotonic() - t0 < 10  # not retried
    assert list(out["error"]) == [f"fetch: host not found: {u}" for u in urls]
    assert not any(is_unexpected(e) for e in out["error"])
    assert reason_kind(out["error"][0]) == reason_kind(out["error"][1])  # one kind, not one per host


@pytest.mark.slow
def _run_on_s3_through_proxy(proxy, s3_endpoint, tmp_path, ray: dict):
    """`lift3d run` (its own process, SIGINT at the default as under a terminal) of 40 small demo images
    into s3 through the proxy, each write task slowed so the run outlasts an outage's start; returns
    (the process, the bucket) once the first commit marker is in the store."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    import yaml

    from pipeline.demo import demo_config, write_demo_data

    bucket = _bucket(s3_endpoint)
    write_demo_data(tmp_path / "data", n=40, width=64, height=48, visibility=False)
    raw = demo_config(tmp_path / "data", f"s3://{bucket}/out")
    raw["storage_options"] = _fast_fail(proxy.url)
    raw["stages"]["metric_depth"]["options"]["delay_s"] = 0.3
    raw["ray"] = {"rows_per_block": 4, **ray}
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(raw))
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo), AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", str(tmp_path / "run.yaml"), "--no-progress"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    fs = s3fs.S3FileSystem(**s3_options(s3_endpoint), skip_instance_cache=True)
    deadline = time.time() + 120
    while time.time() < deadline and not fs.glob(f"{bucket}/out/_commits/*", refresh=True):
        time.sleep(0.2)
    return proc, bucket


def test_a_run_goes_on_through_an_outage_of_its_output_store(proxy, s3_endpoint, tmp_path):
    """The output store refuses connections for 8 s after the first commit: the run waits for it
    and finishes with every image committed once (it ended at the first refused write)."""
    from pipeline.commits import CommitLog
    from pipeline.storage import open_root

    proc, bucket = _run_on_s3_through_proxy(proxy, s3_endpoint, tmp_path, {"storage_retry_s": 120})
    proxy.down()
    assert proc.poll() is None  # the outage starts mid-run
    time.sleep(8)
    back = time.time()
    proxy.up()
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    log = CommitLog(open_root(f"s3://{bucket}/out", s3_options(s3_endpoint)))
    state = log.load()
    assert len(state.done) == 40 and not state.failed
    # Work went on after the store came back (the workers' retry lines go to Ray's worker logs).
    assert max(t.timestamp() for t in log.read_table(["committed_at"]).column("committed_at").to_pylist()) > back


def test_the_run_journal_does_not_hold_the_driver_while_the_store_is_away(proxy, s3_endpoint, monkeypatch):
    """The driver beats between its stop checks: a beat retried for ray.storage_retry_s held a Ctrl-C for
    as long (5-10 minutes at the default, QA). A beat is tried once; the end record is retried at most
    END_RETRY_S, then let go (the run's own outcome stands); with the store back both are written."""
    import json

    from pipeline import runner
    from pipeline.storage import open_root
    from pipeline.writer import write_run_json

    bucket = _bucket(s3_endpoint)
    root = open_root(f"s3://{bucket}/run", _fast_fail(proxy.url), retry_s=300)
    write_run_json(root, {"source": {"type": "folder", "path": "imgs"}}, "0123456789abcdef", {})  # a run's root
    journal = runner.RunJournal.start(root, "0123456789abcdef", 4, False, False, time.time() - 120)
    proxy.down()
    t = time.monotonic()
    journal.beat()  # due: the last one was 120 s ago
    assert time.monotonic() - t < 5
    monkeypatch.setattr(runner, "END_RETRY_S", 2.0)
    t = time.monotonic()
    journal.end("interrupted", 1, 0, 3.0)
    assert 2.0 <= time.monotonic() - t < 10  # retried, but for END_RETRY_S, not the root's 300 s
    proxy.up()
    journal._beat_at = 0.0
    journal.beat()
    journal._beating.join(30)  # a beat is written in a thread of its own
    doc = json.loads(root.read_bytes(journal.path))
    assert doc["outcome"] == "interrupted" and doc["alive_at"] > doc["started_at"]


def test_the_journal_does_not_hold_the_driver_on_a_store_that_never_answers(proxy, s3_endpoint, monkeypatch):
    """A store that accepts connections and never answers (SIGSTOPped, black-holed): one call there takes
    botocore's attempts × its read timeout (~80 s by default; here 3 × 1 s), and a Ctrl-C waited for the
    beat, the end record and the count of late commits in turn (QA: minutes). The beat goes in a thread
    of its own, the end waits END_RETRY_S + END_CALL_S at most, the late count 2 × END_CALL_S."""
    import json

    from pipeline import runner
    from pipeline.commits import CommitLog
    from pipeline.storage import open_root

    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "3")
    monkeypatch.setattr(runner, "END_RETRY_S", 1.0)
    monkeypatch.setattr(runner, "END_CALL_S", 1.0)
    bucket = _bucket(s3_endpoint)
    opts = {**s3_options(proxy.url), "skip_instance_cache": True, "config_kwargs": {"read_timeout": 1}}
    root = open_root(f"s3://{bucket}/run", opts, retry_s=300)
    journal = runner.RunJournal.start(root, "0123456789abcdef", 4, False, False, time.time() - 120)
    proxy.hang()
    t = time.monotonic()
    journal.beat()  # due
    assert time.monotonic() - t < 0.5 and journal._beating.is_alive()  # on its way, unanswered
    t = time.monotonic()
    journal.end("interrupted", 1, 0, 3.0)  # waits for the beat, then for its own write: both bounded
    assert time.monotonic() - t < 1.0 + 1.0 + 1.0 + 1.5
    late = runner._LateCommits(CommitLog(root), journal, set(), set())
    t = time.monotonic()
    assert runner.Interrupted(runner.RunSummary(output="x", config_hash="h"), late).late_commits() == (0, 0)
    assert time.monotonic() - t < 2 * 1.0 + 1.5
    proxy.up()
    journal._beating.join(30)  # the held beat, answered now (end() waits for one at most END_RETRY_S)
    journal.end("interrupted", 1, 0, 3.0)  # answered again: written, last
    doc = json.loads(root.read_bytes(journal.path))
    assert doc["outcome"] == "interrupted"


@pytest.mark.parametrize("outage", ["refused", "hung"])
def test_a_ctrl_c_while_the_output_store_is_away_stops_the_run_without_waiting_out_the_retries(
    proxy, s3_endpoint, tmp_path, outage
):
    """QA: a Ctrl-C during an outage took effect once ray.storage_retry_s had run out (5-10 minutes at
    the default): the driver waited for its journal. Now the end record is let go after END_RETRY_S
    (15 s) and the run ends as interrupted, resumable, with its one line. A store that accepts and never
    answers (hung: each call here 15 s, botocore's read timeout of one attempt) held the driver in its
    beat, its end record and its count of late commits in turn (QA: minutes, then exit 1): each is
    bounded (END_RETRY_S + END_CALL_S, 2 × END_CALL_S)."""
    import signal

    from pipeline.runner import END_CALL_S, END_RETRY_S

    proc, _ = _run_on_s3_through_proxy(proxy, s3_endpoint, tmp_path, {"storage_retry_s": 240, "stall_timeout_s": 600})
    proxy.down() if outage == "refused" else proxy.hang()
    time.sleep(2)
    assert proc.poll() is None
    t = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=200)
    took = time.monotonic() - t
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted after" in err and "to resume" in err, err[-3000:]
    bound = END_RETRY_S + 30 if outage == "refused" else END_RETRY_S + 3 * END_CALL_S + 20
    assert took < bound, f"{took:.0f} s after Ctrl-C (ray.storage_retry_s is 240)"
