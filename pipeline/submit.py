"""`lift3d submit`: run a config on a Ray cluster through the Ray Jobs API.

The job's working_dir is a fresh folder holding this build's `pipeline/` and `operators/`
packages (with numba's cache of their kernels) and the resolved config, so the cluster runs
exactly the code and config that were validated here. The cluster's Python must have lift3d's
dependencies (a Ray image built from this repo, or `--pip` to install them into the job's
runtime_env).
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import tempfile
import time
import zipfile
from pathlib import Path

import yaml

from pipeline.config import RunConfig, absolute_path, config_hash, with_absolute_paths
from pipeline.run_errors import Unreachable

PACKAGES = ("pipeline", "operators")
AGENT_WAIT_S = 60


def resolved_for_cluster(cfg: RunConfig) -> dict:
    """The config as the job will see it (config.with_absolute_paths): the job runs in its own
    working_dir. An absolute path serves a cluster whose nodes share this machine's file system
    (or one node on it); elsewhere put the weights on a shared mount or object store."""
    return with_absolute_paths(cfg).model_dump(mode="json")


def build_working_dir(cfg: RunConfig, into: Path) -> Path:
    """Copy the packages, with numba's cache of the kernels compiled here, and the resolved config
    (as run.yaml) into `into`."""
    here = Path(__file__).resolve().parents[1]
    for pkg in PACKAGES:
        shutil.copytree(here / pkg, into / pkg, ignore=_leave_out)
    (into / "run.yaml").write_text(yaml.safe_dump(resolved_for_cluster(cfg), sort_keys=False))
    return into


def _leave_out(folder: str, names: list[str]) -> set[str]:
    """What the job package leaves out of `folder` (a shutil.copytree ignore): bytecode (the
    cluster's Python writes its own) and numba's cache files of functions the sources no longer
    hold at that line (numba never deletes them: every edit that moves a kernel leaves its old
    entries behind, ~8 MB a version)."""
    out = {n for n in names if n.endswith(".pyc")}
    cached = [n for n in names if n.endswith((".nbi", ".nbc"))] if Path(folder).name == "__pycache__" else []
    if cached:  # `stem.py311.nbi`, `stem.py311.2.nbc`: the last ".py" starts the Python version
        live = _jitted_stems(Path(folder).parent)
        out |= {n for n in cached if n.rsplit(".py", 1)[0] not in live}
    return out


def _jitted_stems(folder: Path) -> set[str]:
    """`module.function-line` of every decorated top-level function of the sources in folder: the
    stem numba names its cache files by (the code's first line, a decorated function's first
    decorator's)."""
    stems = set()
    for src in folder.glob("*.py"):
        try:
            tree = ast.parse(src.read_bytes())
        except (SyntaxError, ValueError):
            continue
        for node in tree.body:
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.decorator_list:
                stems.add(f"{src.stem}.{node.name}-{node.decorator_list[0].lineno}")
    return stems


def zip_working_dir(folder: Path, path: Path) -> Path:
    """The job's working_dir as a zip file of folder's files, which Ray uploads as it is.

    Given a folder, Ray packs it without any `__pycache__` (Ray 2.60's default excludes), and the
    job's workers then compiled every kernel again: ~55 s of CPU in each worker process that lifted,
    on every node, at every job. numba keys its cache by the source's contents (not its modification
    time, which unpacking changes), the CPU and its own version, so nodes of another CPU or numba
    still compile afresh. Entries in sorted order: the same files give the same package (Ray names
    it by its hash and reuses it)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(p for p in folder.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo(f.relative_to(folder).as_posix(), date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = (f.stat().st_mode & 0o777) << 16
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, f.read_bytes())
    return path


def submit(
    cfg: RunConfig,
    address: str,
    pip: list[str] | None = None,
    extra_args: list[str] | None = None,
    wait: bool = True,
    timeout_s: float | None = None,
    echo=print,
    env: dict[str, str] | None = None,
) -> tuple[str, str, int]:
    """Submit the run; returns (job id, final or current status, the command's exit code: exit_code).

    env: environment variables for the job's processes (runtime_env env_vars), e.g. credentials.
    While waiting, the job's log is streamed as it is written. Ctrl-C stops the waiting, not the
    job: Detached is raised after saying how to follow and stop it."""
    client = connect(address)
    output = with_absolute_paths(cfg).output  # as the job gets it (build_working_dir)
    with tempfile.TemporaryDirectory(prefix="lift3d-job-") as tmp:
        wd = build_working_dir(cfg, Path(tmp) / "job")
        runtime_env: dict = {"working_dir": str(zip_working_dir(wd, Path(tmp) / "lift3d-job.zip"))}
        if pip:
            runtime_env["pip"] = list(pip)
        runtime_env["env_vars"] = {**(env or {}), SUBMITTED_ENV: "1"}
        args = " ".join(extra_args or [])
        deadline = time.time() + AGENT_WAIT_S
        while True:
            try:
                job_id = client.submit_job(
                    entrypoint=f"python -m pipeline.cli run run.yaml {args}".strip(),
                    runtime_env=runtime_env,
                    metadata={"lift3d_config_hash": config_hash(cfg), "output": output},
                )
                break
            except RuntimeError as e:
                # A cluster that has just started answers 500 until its job agent is up.
                if "No available agent" not in str(e):
                    raise
                if time.time() > deadline:
                    raise Unreachable(
                        f"the cluster at {address} has no job agent after {AGENT_WAIT_S} s (Ray: 'No available "
                        "agent to submit job'): the head's dashboard agent did not start. Its log says why "
                        "(/tmp/ray/session_latest/logs/dashboard_agent.log on the head); a port another Ray on "
                        "that machine holds (52365) is moved with `ray start --head --dashboard-agent-listen-port N`"
                    ) from None
                time.sleep(2)
    echo(f"submitted {job_id} to {address} (config {config_hash(cfg)}, output {output})")
    follow = (
        f"follow it with `ray job logs -f {job_id} --address {address}`, "
        f"stop it with `ray job stop {job_id} --address {address}`"
    )
    if not wait:
        echo(follow)
        return job_id, str(client.get_job_status(job_id)), 0
    try:
        status = wait_for_job(client, job_id, follow, timeout_s, echo)
        if status == "FAILED" and (hint := missing_module_hint(_job_log_tail(client, job_id))):
            echo(hint)
        return job_id, status, exit_code(client, job_id, status)
    except OSError as e:  # requests' ConnectionError: the head went away (`ray stop`) while the job ran (QA)
        raise Unreachable(
            f"lost the cluster at {address} while waiting for job {job_id} ({type(e).__name__}): the job may have "
            f"ended with it. What it committed is kept: `lift3d status {output}` counts it, and `lift3d submit` "
            "of the same config resumes once the cluster is back"
        ) from None


def _job_log_tail(client, job_id: str) -> str:
    try:
        return client.get_job_logs(job_id)[-4000:]
    except Exception:  # noqa: BLE001 — the dashboard gone: no hint
        return ""


def missing_module_hint(log: str) -> str | None:
    """What to do about a job that died importing lift3d's packages: its entry command is the `python`
    on the PATH that `ray start` had on the head, and a head started as `.venv/bin/ray start` from a
    shell without the venv active runs the system's, which lacks them (QA: every job died with
    `No module named 'typer'`, and nothing said why). Only the driver's own uncaught error counts (at a
    line's start: a worker's lines reach the log prefixed `(pid=...)`, and a backend's missing package is
    a model-load error of its own words)."""
    found = re.findall(r"^ModuleNotFoundError: No module named '([^']+)'", log, re.M)
    if not found and re.search(r"^(/bin/)?(ba|da)?sh: (\d+: |line \d+: )?python: (command )?not found", log, re.M):
        # no `python` on that PATH at all: the job died in the shell, with exit 127 (QA)
        return (
            "hint: the head's shell has no `python`: a job's entry command runs the `python` on the PATH that "
            "`ray start` had on the head; start the head (and workers) with lift3d's environment active "
            "(`source .venv/bin/activate && ray start --head`) (cluster/README.md)"
        )
    if not found:
        return None
    return (
        f"hint: the job's python has no module {found[-1]!r}: a job's entry command runs the `python` on the "
        "PATH that `ray start` had on the head; start the head (and workers) with lift3d's environment active "
        "(`source .venv/bin/activate && ray start --head`), or pass packages with --pip (cluster/README.md)"
    )


SUBMITTED_ENV = "LIFT3D_SUBMITTED"
"""Set in a submitted job's processes: its driver's messages then say to resubmit, not to rerun."""


AWS_VARIABLES = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL", "AWS_PROFILE")


def notes(cfg: RunConfig, env: dict[str, str]) -> list[str]:
    """What the submitter should know before the job goes: local paths the cluster must see, this
    shell's AWS variables the job will not have, credentials that travel in the job's package."""
    from pipeline.config import SOURCE_PATH_FIELDS
    from pipeline.storage import without_secrets

    paths = [("output", cfg.output)] + [
        (f"source.{k}", v) for k in SOURCE_PATH_FIELDS if isinstance(v := getattr(cfg.source, k, None), str) and v
    ]
    out = []
    local = [f"{name} {absolute_path(v)}" for name, v in paths if "://" not in v]  # as the job gets them
    if local:
        out.append(
            f"note: {'; '.join(local)}: local, so the job reads and writes it on the cluster's own disks at "
            "that absolute path (one machine, or a file system the nodes share); use URLs (s3://...) otherwise"
        )
    if any(v.lower().startswith(("s3://", "s3a://")) for _, v in paths):
        unpassed = [n for n in AWS_VARIABLES if n in os.environ and n not in env]
        if unpassed:
            out.append(
                f"note: {', '.join(unpassed)} set in this shell do not reach the job (its processes have the "
                f"cluster's environment): pass them with {' '.join(f'--env {n}' for n in unpassed)}, or rely on "
                "the nodes' own credentials"
            )
    if without_secrets(cfg.storage_options) != cfg.storage_options:
        out.append(
            "note: the credentials in storage_options travel in the job's package (its run.yaml), readable on "
            "the cluster; --env NAME or the nodes' instance role keeps them out of it"
        )
    return out


def connect(address: str):
    """A JobSubmissionClient for the cluster at `address`. Without a scheme Ray reads an address as
    the cluster's GCS (HEAD:6379), and one of a dashboard (HEAD:8265) then hung ~45 s and ended in
    a traceback (QA): such an address is tried as http:// first, then as Ray reads it. A cluster
    that answers neither way is a ConnectionError saying what to give."""
    from ray.job_submission import JobSubmissionClient

    if "://" in address:
        try:
            return JobSubmissionClient(address)
        except ConnectionError as e:  # nothing answers there (Ray's "Failed to connect to Ray at address")
            raise Unreachable(
                f"no Ray dashboard answered at {address} ({_first_line(e)}); is the cluster up, and is that its "
                "dashboard's address (http://HEAD:8265)?"
            ) from None
        except RuntimeError as e:  # a server that is not Ray's dashboard: "Version check returned 404"
            raise Unreachable(
                f"{address} answered, but not as a Ray dashboard with the Jobs API ({_first_line(e)}); give the "
                "dashboard's address, e.g. --address http://HEAD:8265"
            ) from None
    try:
        return JobSubmissionClient(f"http://{address}")
    except Exception as as_http:  # noqa: BLE001 — not a dashboard: the GCS reading
        try:
            return JobSubmissionClient(address)
        except Exception as as_gcs:  # noqa: BLE001 — Ray raises RpcError, ConnectionError, ValueError...
            raise Unreachable(
                f"no Ray cluster answered at {address!r}, as a dashboard (http://{address}: {_first_line(as_http)}) "
                f"or as its GCS ({_first_line(as_gcs)}); give the dashboard's address, e.g. --address http://HEAD:8265"
            ) from None


def _first_line(e: Exception) -> str:
    return f"{type(e).__name__}: {(str(e).strip().splitlines() or [''])[0][:200]}"


def exit_code(client, job_id: str, status: str) -> int:
    """The command's exit code for a job that ended in `status`: 0 when it succeeded, the job's own
    (2 for a config the cluster refused, 130 for a stop) when it ran and failed, else 1."""
    if status == "SUCCEEDED":
        return 0
    try:
        code = client.get_job_info(job_id).driver_exit_code
    except Exception:  # noqa: BLE001 — an older Ray, or the dashboard gone: the status alone
        code = None
    # A code of lift3d's own passes through; another (127: the head's shell found no `python`) is a failure.
    return code if code in (1, 2, 3, 130) else 1


def wait_for_job(client, job_id: str, follow: str, timeout_s: float | None, echo) -> str:
    """Stream the job's log until it ends, then its final status. A broken log stream falls back to
    polling the status; timeout_s (None: none) returns the current one. Ctrl-C: Detached."""
    from ray.job_submission import JobStatus

    terminal = {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED}
    t0 = time.time()
    try:
        try:
            _stream_logs(client, job_id, timeout_s, echo)
        except Exception as e:  # noqa: BLE001 — the log stream broke (the dashboard restarted, a proxy closed it)
            echo(f"(the job's log stream ended: {type(e).__name__}: {e}; waiting for its status instead)")
        status = client.get_job_status(job_id)
        while status not in terminal:  # the stream ended early, or a moment before the status turned
            if timeout_s is not None and time.time() - t0 > timeout_s:
                echo(f"still {status} after {timeout_s:.0f}s; {follow}")
                return str(status)
            time.sleep(POLL_S)
            status = client.get_job_status(job_id)
    except KeyboardInterrupt:
        echo(f"stopped waiting; job {job_id} keeps running on the cluster: {follow}")
        raise Detached(job_id) from None
    return str(status)


POLL_S = 1.0


class Detached(KeyboardInterrupt):
    """Ctrl-C while waiting for a submitted job: the job goes on."""

    def __init__(self, job_id: str):
        super().__init__(job_id)
        self.job_id = job_id


def _stream_logs(client, job_id: str, timeout_s: float | None, echo) -> bool:
    """Print the job's log as it is written until the stream ends (True; normally when the job
    does) or timeout_s passes (False). A broken stream raises."""
    import asyncio

    async def follow():
        async for chunk in client.tail_job_logs(job_id):
            if chunk:
                echo(chunk.rstrip("\n"))

    try:
        asyncio.run(asyncio.wait_for(follow(), timeout_s))
    except (TimeoutError, asyncio.TimeoutError):  # one class from Python 3.11, two before
        return False
    return True
