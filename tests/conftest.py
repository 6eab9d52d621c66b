"""Shared fixtures: the shared reference data folder and one local Ray per test session."""

import logging
import os
import uuid
from pathlib import Path

import pytest

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_AUTH_MODE", "disabled")

SHARED_DATA = Path(os.environ.get("LIFT3D_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared reference data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def ray_local():
    """A local Ray with 2 CPUs for the whole session (starting Ray costs seconds). A private one, as
    `lift3d run` starts: a `ray start` cluster on the machine (a developer's, another session's) is
    not joined (ray.init() joined it and then refused num_cpus)."""
    import ray
    from ray.data import DataContext

    if not ray.is_initialized():
        kw = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        ray.init(address="local", num_cpus=2, **kw)
    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def s3_endpoint():
    """A real S3-compatible HTTP server (moto) on a free loopback port, for the whole session.

    Clients pass key/secret "testing" and endpoint_url, and no region_name (with one, moto's
    bucket creation fails)."""
    pytest.importorskip("s3fs")
    server_mod = pytest.importorskip("moto.server")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AWS_ACCESS_KEY_ID", "testing")
        mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        server.start()
        host, port = server.get_host_and_port()
        try:
            yield f"http://{host}:{port}"
        finally:
            server.stop()


def s3_options(endpoint: str) -> dict:
    """fsspec options for the moto server. No region_name: with one, moto's bucket creation fails."""
    return {"key": "testing", "secret": "testing", "client_kwargs": {"endpoint_url": endpoint}}


@pytest.fixture(params=["local", "memory", "s3"])
def any_root(request, tmp_path):
    """The same storage Root API on three real backends: local disk, memory://, S3 (moto)."""
    from pipeline.storage import open_root

    if request.param == "local":
        yield open_root(tmp_path / "out")
    elif request.param == "memory":
        r = open_root(f"memory://lift3d-test-{uuid.uuid4().hex}")
        yield r
        if r.fs.exists(r.path()):
            r.fs.rm(r.path(), recursive=True)
    else:
        bucket = f"lift3d-{uuid.uuid4().hex[:12]}"
        r = open_root(f"s3://{bucket}/run", s3_options(request.getfixturevalue("s3_endpoint")))
        r.fs.mkdir(bucket)
        yield r
