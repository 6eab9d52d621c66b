"""The `lift3d` command line."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import typer

from pipeline import interrupts
from pipeline.config import ConfigError, address_problem, config_hash, load_config
from pipeline.run_errors import (
    CONTROLS,
    Unreachable,
    model_load_error,
    ray_died,
    shown,
    storage_error,
    stray_deaths,
    task_os_error,
)
from pipeline.storage import json_report_path, write_json_report
from pipeline.submit import SUBMITTED_ENV


class _Commands(typer.core.TyperGroup):
    """Every command ends a file or object-store failure with one line and exit 1 (an OSError: a
    root or source that cannot be read or written, permissions, a full disk; storage_error), any
    other exception (a bug) with its traceback and exit 3, so that a scheduler can tell a crash from
    work that failed, a Ctrl-C it does not handle itself with one line and exit 130 (typer exits
    silently), and output into a pipe whose reader has gone (`| head`) quietly."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except BrokenPipeError:  # `lift3d status ROOT | head`: the reader has all it wants
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 — Python flushes stdout at exit
            return None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None
        except Exception as e:
            if type(e).__module__.partition(".")[0] in ("typer", "click"):
                raise  # --help's exit, usage errors: click handles them (older typers use click's own)
            if interrupts.signalled():  # a Ctrl-C that a library turned into another exception
                typer.echo("interrupted", err=True)
                raise typer.Exit(130) from None
            if isinstance(e, Unreachable):  # already worded: no class name before it
                _fail(str(e), code=1)
            msg = storage_error(e)
            if msg is None and not isinstance(e, OSError):
                traceback.print_exc()
                name = type(e).__name__
                _fail(f"lift3d: internal error ({name}), a bug: please report it with the traceback above", code=3)
            _fail(msg or f"{type(e).__name__}: {e}", code=1)


app = typer.Typer(
    cls=_Commands,
    help=(
        "lift3d: lift 2D image datasets into metric, gravity-aligned 3D scenes with their "
        "annotations, on Ray. Start with `lift3d demo`, then `lift3d run CONFIG`.\n\n"
        "Exit codes: 0 done (also a --retry-failed run whose images were all bad again); 1 the work failed "
        "(every image of a run, a stall, an error streak, a model that would not load, a storage error, scenes an "
        "export could not read, a frame eval could not lift); "
        "2 a config or usage error, refused before anything ran; 3 an internal error (a bug; the traceback is "
        "printed); 130 stopped by Ctrl-C, SIGTERM or SIGHUP (committed work is kept)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Plain click help: typer's rich panels print `<bool>` beside every flag (as if it took a value),
    # read `[low, high]` in a help text as markup and drop it, and squeeze options into a column
    # a third of the terminal wide.
    rich_markup_mode=None,
)

SET_HELP = "Override a config value, e.g. --set stages.metric_depth.batch_size=8 (repeatable)."


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"lift3d {version('lift3d')}")
        except PackageNotFoundError:  # run from a checkout that was never installed
            typer.echo("lift3d (not installed: no version)")
        raise typer.Exit()


@app.callback()
def _root(
    _version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print lift3d's version and exit."
    ),
) -> None:
    """The commands below (`lift3d COMMAND --help` for each)."""


DEMO_MARKER = ".lift3d-demo"  # in a folder `lift3d demo` made, so that only such a folder is ever replaced


def _old_demo_folder(out: Path) -> bool:
    """A folder an earlier `lift3d demo` made before it left DEMO_MARKER: only its data/ (with the
    demo's frames.jsonl and truth.json) and lifted/."""
    names = {p.name for p in out.iterdir()}
    return (
        names <= {"data", "lifted"}
        and (out / "data" / "truth.json").is_file()
        and (out / "data" / "frames.jsonl").is_file()
    )


def _exports_of(root: Path, out: Path) -> list[str]:
    """The folders in out that hold an export of the run root at root (their labels.json names it)."""
    found = []
    for d in out.iterdir() if out.is_dir() else ():
        try:
            doc = json.loads((d / "labels.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        ident = doc.get("exported_from") if isinstance(doc, dict) else None
        if isinstance(ident, dict) and ident.get("root") == os.path.abspath(root):
            found.append(d.name)
    return found


def _fail(msg: str, code: int = 2) -> None:
    typer.secho(msg, fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _output_root(root: str, set_: list[str] = ()) -> tuple[str, dict | None]:
    """(output root, storage_options) of a ROOT argument: a path/URL as given, or a run config YAML,
    whose `output` and `storage_options` are used (an S3 endpoint set only there needs this), after
    the --set overrides `lift3d run` was given. The config's weights need not be here: these commands
    only read the run's outputs."""
    output, storage_options, _ = _root_and_config(root, set_)
    return output, storage_options


def _root_and_config(root: str, set_: list[str] = ()):
    """_output_root's (output root, storage_options), and the config when ROOT names one (else None)."""
    if root.lower().endswith((".yaml", ".yml")) and Path(root).is_file():
        try:
            cfg = load_config(root, list(set_), check_model_paths=False)
        except ConfigError as e:
            _fail(str(e))
        return cfg.output, cfg.storage_options, cfg
    if set_:
        _fail(f"--set overrides a config's values: ROOT must then be a run config YAML, not {root!r}")
    return root, None, None


ROOT_SET_HELP = (
    "With a config ROOT: override one of its values as `lift3d run --set` did, e.g. --set output=s3://b/run2 "
    "(repeatable)."
)


def _status_command(config: Path, set_: list[str], cfg) -> str:
    """The `lift3d status` that reads a run's root: by its URL or path, or, when the config sets
    storage_options (an S3 endpoint, credentials), by the config and its --set overrides, since the
    URL alone would be read without them (QA: the hint after a Ctrl-C failed to connect)."""
    import shlex

    if os.environ.get(SUBMITTED_ENV):  # a job: its run.yaml is the job package's, not the submitter's file
        return f"lift3d status {cfg.output}" + (" (or lift3d status CONFIG)" if cfg.storage_options else "")
    if not cfg.storage_options:
        return f"lift3d status {cfg.output}"
    return "lift3d status " + shlex.join([str(config), *(a for kv in set_ for a in ("--set", kv))])


def _quiet_ray_data() -> None:
    """lift3d draws its own progress bar; Ray Data's per-operator bars would interleave with it.

    Also: no automatic `ray.init()` from a Ray call after the run has shut Ray down (a stopped run's
    threads started a second local Ray while the process exited)."""
    os.environ.setdefault("RAY_ENABLE_AUTO_CONNECT", "0")  # read when ray is first imported
    from ray.data import DataContext

    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False
    # ...and it says so on every run ("Progress bars disabled. To enable, ...").
    logging.getLogger("ray.data._internal.progress").setLevel(logging.ERROR)
    # ...and each run ended with its INFO line ("✔️  Dataset dataset_… execution finished in 2.09
    # seconds") above lift3d's own summary; its warnings still show.
    logging.getLogger("ray.data._internal.execution.streaming_executor").setLevel(logging.WARNING)
    # ...and a task's exception that aborts the execution was logged, with advice on
    # DataContext.max_errored_blocks, before it is raised here, where the command words it (one line
    # for a storage failure) or shows its traceback once.
    logging.getLogger("ray.data._internal.execution.streaming_executor_state").addFilter(_not_the_abort)
    # ...and a model actor that could not load its model read to Ray Data as a bug of its own ("please
    # open an issue on the Ray project"), with ~95 lines of its stack: `run` says it in one line, as
    # it does a store that stayed away and a full output root (Ray's line promised a stack trace
    # that never followed: QA).
    logging.getLogger("ray.data.exceptions").addFilter(_not_worded_by_run)
    # ...and the model actor's death was announced once more ("actors died during initialization ...;
    # failing execution") above the line that says why.
    logging.getLogger("ray.data._internal.execution.operators.actor_pool_map_operator").addFilter(
        lambda record: "died during initialization" not in record.getMessage()
    )
    # ...and the GCS pushed the dead actor's traceback to the driver once more, as a "(raylet) Task
    # ... get_location failed. There are infinite retries remaining" message (~150 lines, QA), which
    # Ray prints whatever log_to_driver says. Only messages naming a BackendUnavailable are dropped.
    _drop_raylet_messages_naming("BackendUnavailable")


def _drop_raylet_messages_naming(word: str) -> None:
    """Ray's driver prints the error messages the GCS pushes to it (ray._private.worker.listen_error_messages
    → print_to_stdstream); drop those that name `word`. Left as it is on a Ray without that function."""
    import ray._private.worker as ray_worker

    show = getattr(ray_worker, "print_to_stdstream", None)
    if show is None or getattr(show, "lift3d_filtered", False):
        return

    def filtered(data, ignore_prefix: bool):
        if data.get("pid") == "raylet" and any(word in str(line) for line in data.get("lines", ())):
            return None
        return show(data, ignore_prefix)

    filtered.lift3d_filtered = True
    ray_worker.print_to_stdstream = filtered


def _not_the_abort(record: logging.LogRecord) -> bool:
    return "Dataset execution will now abort" not in record.getMessage()


def _not_worded_by_run(record: logging.LogRecord) -> bool:
    """False for Ray Data's records of the exceptions `run` words in one line (model_load_error,
    storage_error, task_os_error, stray_deaths): it logs them while handling the exception
    (sys.exc_info), before raising it to `run`."""
    exc = record.exc_info[1] if record.exc_info else sys.exc_info()[1]
    worded = (model_load_error, storage_error, task_os_error, stray_deaths)
    return exc is None or all(f(exc) is None for f in worded)


def _stop_ray_and_exit(
    message: str, code: int, red: bool = False, after: Callable[[], str | None] | None = None
) -> None:
    """Say how the run ended, then stop Ray and exit with `code`. The message goes first: should a
    thread touch Ray after the shutdown, Ray's core worker ends the process at once (exit 1, "The
    core worker has already been shutdown"), which happened to about every other Ctrl-C typed in a
    terminal (QA); _quiet_shutdown stops the thread that did. after: called once Ray has stopped;
    a line it returns is said too."""
    with _held_signals(code) as held:
        typer.secho(message, fg=typer.colors.RED if red else None, err=True)
        sys.stderr.flush()
        sys.stdout.flush()
        _quiet_shutdown()
        held.rearm()
        if after is not None and (line := after()):
            typer.secho(line, err=True)
    raise typer.Exit(code)


class _Held:
    """The exit code a second signal ends the process with, while _held_signals holds them off."""

    def __init__(self, code: int) -> None:
        self.code = code
        self.handlers: dict[int, Callable] = {}

    def rearm(self) -> None:
        """Set the handlers again after ray.shutdown: its core worker puts SIGINT and SIGTERM back to the
        OS default as it stops (signal.getsignal still names the Python handler), so from there to the end
        of the shutdown a second signal ends the process by the signal itself (exit −15, or 130/143 as a
        shell reports it), at once all the same."""
        for sig, handler in self.handlers.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def _held_signals(code: int = 0):
    """SIGINT, SIGTERM and SIGHUP held off while the command says how a run ended and stops Ray: the
    shutdown takes seconds, and a signal in it (left to atexit, under Ray's own SIGTERM handler, which
    the run restores when it ends) printed a traceback from the atexit hook and ended the command
    with 1, 0, 15 or 143 by chance (QA). The first signal is answered with a line and the work goes
    on, the exit code staying the run's; a second ends the process at once with `held.code` (or by the
    signal, during the last part of Ray's shutdown: _Held.rearm). In the
    command line's own process (`lift3d`) any signal after that ends it with that code too: the command
    is over; elsewhere (tests, a notebook) the handlers before are put back."""
    held = _Held(code)
    if threading.current_thread() is not threading.main_thread():
        yield held
        return
    seen: list[int] = []

    def handler(signum, frame) -> None:
        if seen:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(held.code)
        seen.append(signum)
        sys.stderr.write("the run has ended; stopping Ray (a second signal quits at once)\n")
        sys.stderr.flush()

    names = ("SIGINT", "SIGTERM", "SIGHUP")
    # Signals the command was started with ignored stay ignored (runner.run leaves them so too).
    held.handlers = {
        sig: handler
        for name in names
        if (sig := getattr(signal, name, None)) is not None and signal.getsignal(sig) is not signal.SIG_IGN
    }
    previous = {sig: signal.signal(sig, handler) for sig in held.handlers}
    try:
        yield held
    finally:
        for sig, old in previous.items():
            if interrupts.command_process:
                signal.signal(sig, lambda signum, frame: os._exit(held.code))
                continue
            # Ray's SIGTERM handler (ray.init's) has nothing left to stop: the default ends the process.
            stale = (getattr(old, "__module__", "") or "").startswith("ray")
            signal.signal(sig, signal.SIG_DFL if old is None or stale else old)


def _interrupted_before_the_run() -> None:
    """Ctrl-C before `lift3d run` lifted anything: one line, exit 130, and the process (pipeline/__main__.py)
    told to skip the interpreter's finalisation: landing in an import (ray.data's), the interrupt left
    modules half done whose exit hooks then ended the process by SIGINT (exit -2, CI). Ray, if it
    started, is stopped first."""
    if "ray" in sys.modules:
        with contextlib.suppress(Exception):  # a Ray half imported has nothing to stop
            _quiet_shutdown()
    typer.echo("interrupted before the run started; nothing was lifted", err=True)
    interrupts.exit_without_finalising = True
    raise typer.Exit(130)


def _quiet_shutdown() -> None:
    """Stop Ray under a stopped run without its threads' tracebacks. Ray Data's executor of the
    stopped dataset still runs its scheduling loop in a thread of its own: it is shut down first
    (it joins that thread), since its next call into Ray after ray.shutdown would end the process."""
    import threading

    import ray

    for name in ("ray", "ray.data"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    try:
        from ray.data._internal.execution.streaming_executor import StreamingExecutor
    except ImportError:  # another Ray: leave its threads be
        StreamingExecutor = ()  # noqa: N806
    for t in threading.enumerate():
        if isinstance(t, StreamingExecutor) and t.is_alive():
            try:
                t.shutdown(force=True)
            except Exception:  # noqa: BLE001 - best effort: Ray is being stopped anyway
                pass
    threading.excepthook = lambda args: None
    ray.shutdown()


def _run_worded(cfg, status: str, resume: str, **kwargs):
    """runner.run(cfg, **kwargs), every way it ends short said in a line, Ray stopped and the command
    exited with its code (_stop_ray_and_exit): a stop (130), an error streak, a stall, workers dying, a
    task's OS error, a model that will not load (1), a bad config (2). status: the root's `lift3d
    status` command; resume: what a stopped run's line ends with ("run the same command again to resume")."""
    from pipeline import runner

    try:
        interrupts.raise_if_swallowed()
        return runner.run(cfg, **kwargs)
    except runner.Interrupted as e:
        s, stopped = e.summary, e

        def late() -> str | None:  # once Ray has stopped: the writes that were running committed by then
            ok, failed = stopped.late_commits()
            if not (ok or failed):
                return None
            return (
                f"while Ray stopped, {ok + failed} more committed: this run lifted {s.ok} and failed {s.failed} in all"
            )

        _stop_ray_and_exit(
            # "so far": writes already running may still commit while Ray stops (counted after it: late)
            f"interrupted after {s.wall_s:.0f} s: {s.ok} lifted and {s.failed} failed in this run so far (committed "
            f"images are kept; {status} counts them); {resume}",
            130,
            after=late,
        )
    except runner.ErrorStreak as e:
        s = e.summary
        why = str(e).replace(f"lift3d status {cfg.output} ", f"{status} ")
        _stop_ray_and_exit(
            f"{why}\nThis run lifted {s.ok} and recorded {s.failed} as failed in {s.wall_s:.0f} s.", 1, red=True
        )
    except KeyboardInterrupt:  # before the run started (loading, planning): nothing was lifted
        _interrupted_before_the_run()
    except (runner.StallError, runner.RootGone, runner.RayStartError) as e:
        _stop_ray_and_exit(str(e), 1, red=True)  # without the stop, ~70 lines of Ray tracebacks followed (QA)
    except (ConfigError, ValueError) as e:
        _fail(str(e), code=2)
    except Exception as e:
        if (died := stray_deaths(e) or ray_died(e)) is not None:
            _stop_ray_and_exit(f"stopped: {died}", 1, red=True)
        msg = model_load_error(e)
        if msg is None:
            failed = task_os_error(e) if storage_error(e) is None else None
            if failed is None:
                raise
            line, code = failed
            fix = "free space there" if code in runner.NO_SPACE_ERRNOS else "fix the cause"
            _stop_ray_and_exit(
                f"stopped: a task failed with {line}\nCommitted images are kept, and the "
                f"images in flight were not recorded ({status}); {fix}, then rerun the same command to resume.",
                1,
                red=True,
            )
        _stop_ray_and_exit(
            f"a model stage could not start: {msg}\nCommitted images are kept ({status}); "
            "rerun the same command once the model loads.",
            1,
            red=True,
        )


@app.command(short_help="Lift a config's images to 3D scenes; resumes its output root.")
def run(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Run config YAML (see configs/)."),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=SET_HELP),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Re-run images recorded as failed."),
    force_config: bool = typer.Option(False, "--force-config", help="Continue a root made with another config."),
    address: str = typer.Option(
        None,
        "--address",
        help="Join this Ray cluster: its GCS address HEAD:6379, from a node of it; default RAY_ADDRESS, else a "
        "private local Ray. The dashboard's http://HEAD:8265 is for `lift3d submit` (Ray Client's ray:// cannot "
        "run Ray Data).",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the live progress bar."),
    limit: int = typer.Option(
        None, "--limit", min=1, help="Lift at most N more images this run (--set limit=N; the next run N more)."
    ),
) -> None:
    """Lift every image of the config's source; resumes an existing output root."""
    if problem := address_problem(address):  # Ray's refusal spoke of RAY_ADDRESS (QA)
        _fail(f"--address {address}: {problem}")
    try:
        from pipeline import runner

        try:
            cfg = load_config(config, [*set_, *([f"limit={limit}"] if limit is not None else [])])
        except ConfigError as e:
            _fail(str(e))
        env = "" if address or cfg.ray.address else os.environ.get("RAY_ADDRESS", "")
        if problem := address_problem(env):  # set for `ray job submit`, say
            _fail(f"RAY_ADDRESS {env}: {problem}")
        _quiet_ray_data()  # imports ray.data: a second or more
    except KeyboardInterrupt:
        _interrupted_before_the_run()
    except Exception:
        if interrupts.signalled():  # a Ctrl-C a library turned into another exception (pydantic's SchemaError)
            _interrupted_before_the_run()
        raise
    import ray

    ray_was_up = ray.is_initialized()  # a caller's Ray (tests, a notebook) is left running
    again = "submit the same config again" if os.environ.get(SUBMITTED_ENV) else "run the same command again"
    summary = _run_worded(
        cfg,
        _status_command(config, set_, cfg),
        f"{again} to resume",
        retry_failed=retry_failed,
        force_config=force_config,
        address=address,
        progress=progress,
        warn=lambda text: typer.echo(text, err=True),
    )
    with _held_signals() as held:  # the run is over: a signal now changes nothing (_held_signals)
        typer.echo(summary.line())
        kinds = list(runner.reason_kinds(summary.failures.elements()).items())
        for kind, k in kinds[:10]:
            typer.echo(f"  failed ×{k['n']}: {shown(k['example'] if k['same'] else kind)}")
        if len(kinds) > 10:
            more = f"{_status_command(config, set_, cfg)} --failed lists them"
            typer.echo(f"  ... {len(kinds) - 10} more kinds of failure ({more})")
        _echo_skipped(summary.skipped_counts(), "  ")
        if summary.failed and not summary.ok:
            text, held.code = nothing_lifted(summary, retry_failed, _status_command(config, set_, cfg))
            typer.echo(text, err=True)
        sys.stdout.flush()
        if not ray_was_up:  # the run started Ray: stopped here, not in an atexit hook
            _quiet_shutdown()
            held.rearm()
    if held.code:
        raise typer.Exit(held.code)


def nothing_lifted(summary, retry_failed: bool, status: str | None = None) -> tuple[str, int]:
    """The last line and exit code of a run in which every image failed. That is a failed job (1),
    except a --retry-failed run over images recorded as failed before that failed again, each for a
    reason of its own (a corrupt or missing file): a scheduled retry must not read as broken (0).
    status: the `lift3d status` command of the root (_status_command)."""
    if retry_failed and summary.failed_again == summary.failed and not summary.unexpected:
        where = f"{status or f'lift3d status {summary.output}'} --failed lists them"
        return f"the {summary.failed} retried image(s) failed again, each for a reason of its own ({where})", 0
    if retry_failed and summary.failed_again:
        # Say which part makes it a failed job: images new to this root, or failures no rule foresaw.
        new = summary.failed - summary.failed_again
        why = [
            f"{new} new to this root" if new else "",
            f"{summary.unexpected} failed unexpectedly" if summary.unexpected else "",
        ]
        return f"every image of this run failed ({summary.failed_again} retried; {', '.join(w for w in why if w)})", 1
    return "every image of this run failed", 1


@app.command(short_help="The same run as a job on a Ray cluster (Ray Jobs API).")
def submit(
    config: Path = typer.Argument(
        ..., metavar="CONFIG", help="Run config YAML; its output should be on shared storage (s3://...)."
    ),
    address: str = typer.Option(
        None, "--address", help="Ray dashboard address, e.g. http://HEAD:8265 (default: RAY_ADDRESS)."
    ),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=SET_HELP),
    pip: list[str] = typer.Option(
        [], "--pip", metavar="REQUIREMENT", help="Extra pip requirement for the job's runtime_env (repeatable)."
    ),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Re-run images recorded as failed."),
    force_config: bool = typer.Option(False, "--force-config", help="Continue a root made with another config."),
    wait: bool = typer.Option(
        True,
        "--wait/--no-wait",
        help="Wait for the job, printing its log as it runs (Ctrl-C stops waiting, not the job).",
    ),
    env: list[str] = typer.Option(
        [],
        "--env",
        metavar="NAME[=VALUE]",
        help="Set an environment variable in the job's processes: NAME=VALUE, or NAME alone to pass this "
        "shell's value (e.g. --env AWS_ACCESS_KEY_ID --env AWS_SECRET_ACCESS_KEY --env AWS_ENDPOINT_URL). "
        "Repeatable. Values are visible to whoever can read the cluster's job list.",
    ),
) -> None:
    """Run a config on a Ray cluster through the Ray Jobs API (same config, same code)."""
    from pipeline.submit import Detached
    from pipeline.submit import notes as submit_notes
    from pipeline.submit import submit as submit_job

    try:
        cfg = load_config(config, set_, check_model_paths=False)  # weights may be on the cluster only: the job checks
    except ConfigError as e:
        _fail(str(e))
    address = address or os.environ.get("RAY_ADDRESS")
    if not address:
        _fail("no cluster address: pass --address http://HEAD:8265 or set RAY_ADDRESS")
    env_vars = {}
    for item in env:
        name, eq, value = item.partition("=")
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):  # what a shell can export (QA: `1BAD=x` went)
            _fail(f"--env {item!r}: {name!r} is no environment variable name (letters, digits, _; not a digit first)")
        if not (eq or name in os.environ):
            _fail(f"--env {item!r}: give NAME=VALUE, or the NAME of a variable set in this shell")
        env_vars[name] = value if eq else os.environ[name]
    extra = (["--retry-failed"] if retry_failed else []) + (["--force-config"] if force_config else [])
    for line in submit_notes(cfg, env_vars):
        typer.echo(line, err=True)
    try:
        job_id, state, code = submit_job(
            cfg, address, pip=pip, extra_args=extra, wait=wait, echo=typer.echo, env=env_vars
        )
    except Detached:
        raise typer.Exit(130) from None
    typer.echo(f"job {job_id}: {state}")
    if code:  # the job's own: 2 for a config the cluster refused, 1 for failed work, 130 for a stop
        raise typer.Exit(code)


_ESCAPES = {**CONTROLS, ord("\\"): "\\\\"}


def _field(text: object) -> str:
    """One field of a tab-separated line: a file name may hold a tab, a newline or a terminal's escape
    code; each control character is written \\t, \\n, \\r or \\xNN, and a backslash \\\\ (reversible)."""
    return str(text).translate(_ESCAPES)


@app.command(short_help="Done / failed / remaining counts of a root, its last run.")
def status(
    root: str = typer.Argument(
        ...,
        metavar="ROOT",
        help="Output root (path or URL) of a run, or the run's config YAML: its output and storage_options "
        "are used (an S3-compatible endpoint set only in the config needs this), and a note says when "
        "`lift3d run` of that config would refuse the root (the counts are the root's).",
    ),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=ROOT_SET_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
    failed: bool = typer.Option(
        False,
        "--failed",
        help="List every failed image: its id and reason, tab-separated, one a line (a backslash, tab, "
        "newline or carriage return inside either is written \\\\, \\t, \\n, \\r, another control character \\xNN).",
    ),
) -> None:
    """Done / failed (by kind of reason) / remaining counts of an output root, its last run and rate."""
    import shlex

    from pipeline import runner

    again = "lift3d status " + shlex.join([root, *(a for kv in set_ for a in ("--set", kv))])  # as typed
    try:
        root, storage_options, cfg = _root_and_config(root, set_)
        if failed:
            for image_id, reason in runner.failed_images(root, storage_options).items():
                typer.echo(f"{_field(image_id)}\t{_field(reason)}")  # `| head`: the group's BrokenPipe rule
            return
        st = runner.status(root, storage_options, cfg)
    except (ConfigError, ValueError) as e:
        _fail(str(e))
    if as_json:
        typer.echo(json.dumps(st, indent=2))
        return
    typer.echo(f"{st['output']}  (config {st['config_hash']})")
    typer.echo(f"  done      {st['done']}")
    typer.echo(f"  failed    {st['failed']}" + (f"  (list them: {again} --failed)" if st["failed"] else ""))
    kinds = list(st["failed_by_kind"].items())
    for kind, k in kinds[:15]:
        typer.echo(f"    ×{k['n']}  {shown(k['example'] if k.get('same', k['n'] == 1) else kind)}")
    if len(kinds) > 15:
        typer.echo(f"    ... {len(kinds) - 15} more kinds ({sum(k['n'] for _, k in kinds[15:])} images)")
    if st["remaining"] is not None:
        where = "the latest run's source (--force-config: not run.json's)" if st.get("source_of") else "the source"
        typer.echo(f"  remaining {st['remaining']}  (of {st['total']} in {where})")
        if st.get("not_in_source"):
            typer.echo(f"  note      {st['not_in_source']} done or failed image(s) are no longer in the source")
    else:
        typer.echo(f"  remaining unknown: the source is unreadable here ({st.get('source_unreadable', '')[:300]})")
    last = st.get("last_run")
    if last:
        started = runner.format_time(last["started_at"])
        how = last["outcome"]
        if not how:
            seen = last.get("alive_at") or last["started_at"]
            ago = time.time() - seen
            # A run that ended while the store was away may have had its end record let go (END_RETRY_S).
            if last.get("gone"):
                how = (
                    f"no end recorded: killed, or ended while the store was away (its process, pid {last['pid']} on "
                    "this host, is gone)"
                )
            elif ago <= runner.STALE_S:
                how = f"running (alive {ago:.0f} s ago)"
            else:
                when = runner.format_time(seen)
                how = f"no end recorded: killed, or ended while the store was away; last seen {when}"
        if last.get("error"):
            how = f"{how} ({last['error']})"
        done = f", {last['ok']} lifted, {last['failed']} failed" if last.get("ok") is not None else ""
        typer.echo(f"  last run  started {started} (config {last['config_hash']}): {how}{done}")
    if st.get("skipped_annotations"):  # the root's runs' (status_counts)
        _echo_skipped(st["skipped_annotations"], "  ")
    if st.get("config_hashes"):
        mixed = ", ".join(f"{h} ×{n} run(s)" for h, n in st["config_hashes"].items())
        typer.echo(f"  note      written with more than one config (--force-config): {mixed}")
    if st.get("outputs_revs"):
        revs = ", ".join(f"{r} ×{n} run(s)" for r, n in st["outputs_revs"].items())
        typer.echo(f"  note      scenes of more than one outputs revision (camera.json names each): {revs}")
    if st.get("images_per_s"):
        w = st["rate_window"]
        which = "latest run" if (st.get("last_run") or {}).get("ok") else "latest run that lifted images"
        latest = f"{which}: {w['images']} image{'' if w['images'] == 1 else 's'} in {w['seconds']:.0f} s"
        typer.echo(f"  rate      {st['images_per_s']} images/s ({latest})")
    if st.get("config_mismatch"):
        # The counts above are the root's (its run.json's source), not this config's: `lift3d run`
        # of the config would refuse the root, which the counts alone did not say (QA).
        text = st["config_mismatch"].replace("\n", "\n            ")
        typer.secho(
            f"  note      this config is not the root's: `lift3d run` of it would refuse it. {text}", fg="yellow"
        )


def _echo_skipped(skipped: dict | None, indent: str) -> None:
    """The annotations a run's lifted scenes left out (RunSummary.skipped_counts), by kind: the images
    were lifted, so the failures said nothing of a half-broken annotation file (QA)."""
    if not skipped:
        return
    typer.echo(
        f"{indent}annotations skipped: {skipped['annotations']} in {skipped['scenes']} lifted scene(s), not lifted "
        "(each scene's camera.json names them under skipped_annotations; lift3d report counts the root's)"
    )
    for kind, k in list(skipped["kinds"].items())[:5]:
        typer.echo(f"{indent}  ×{k['n']}: {shown(k['example'] if k['same'] else kind)}")
    if len(skipped["kinds"]) > 5:
        typer.echo(f"{indent}  ... more kinds")


@app.command("export", short_help="Committed scenes as LL3DA or TGNN training files.")
def export_(
    root: str = typer.Argument(
        ...,
        metavar="ROOT",
        help="Output root (path or URL) of a run, or the run's config YAML: its output and storage_options "
        "are used, for OUT too.",
    ),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=ROOT_SET_HELP),
    # Checked below, not an Enum: typer's Enum conversion put pydantic's "Value error, " in click's message.
    fmt: str = typer.Option(
        ...,
        "--format",
        metavar="[ll3da|tgnn]",
        help="ll3da (VoteNet/ScanNet .npy files) or tgnn (one .pth a scene). Pointcept reads a root as it is "
        "(`lift3d splits`).",
    ),
    out: str = typer.Option(
        ...,
        "--out",
        help="Folder/URL for the files (flat, plus scans.txt and labels.json); not ROOT itself nor one of its "
        "folders, nor another run's root. It holds one root's export in one format: a rerun overwrites with the "
        "same bytes; another root's or format's export there, or a scans.txt/labels.json no export wrote, is "
        "refused.",
    ),
    max_points: int = typer.Option(
        None,
        "--max-points",
        min=0,
        help="Keep at most N points per scene, a random subset fixed by the image id; 0 keeps all. "
        "Default: 50000 for ll3da (as LL3DA's own preprocessing), all for tgnn.",
    ),
    limit: int = typer.Option(None, "--limit", min=1, help="Export only the first N committed scenes (by image id)."),
    workers: int = typer.Option(4, "--workers", min=1, help="Scenes read, converted and written at once."),
    val: float = typer.Option(
        None,
        "--val",
        min=0.0,
        max=0.999,
        help="Also list the scans in scans_train.txt and scans_val.txt, this share held out, each image on the "
        "side `lift3d splits` puts it (the same images as Pointcept's split). Without it, the share of the root's "
        "last split (splits/share.json), else that of this folder's last export, else none; --val 0 writes no "
        "split lists.",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the live progress bar."),
) -> None:
    """Write the committed scenes of a run as LL3DA or TGNN training files.

    ll3da, per scene: <scan>_aligned_vert.npy (N×9 float32: x y z r g b nx ny nz), _sem_label.npy
    (segment + 1, 0 = unannotated), _ins_label.npy (instance + 1, 0 = none), _aligned_bbox.npy (K×8: cx cy
    cz dx dy dz label object_id). tgnn, per scene: <scan>.pth = torch.save((xyz − mean, rgb/127.5 − 1,
    segment, instance)), −100 = ignore; read it with torch.load(f, weights_only=False). Both: scans.txt and
    labels.json (label → category), and with a split scans_train.txt / scans_val.txt. Details:
    docs/conventions.md, "Export".
    """
    from pipeline.export import export

    if fmt not in ("ll3da", "tgnn"):
        hint = " (Pointcept reads a root as it is: `lift3d splits`)" if fmt.lower() == "pointcept" else ""
        raise typer.BadParameter(f"{fmt!r} is not one of 'll3da', 'tgnn'{hint}", param_hint="'--format'")
    try:
        root, storage_options = _output_root(root, set_)
        summary = export(
            root,
            out,
            fmt,
            max_points=max_points,
            limit=limit,
            storage_options=storage_options,
            workers=workers,
            progress=progress,
            val=val,
        )
    except (ConfigError, ValueError) as e:  # ExportError is a ValueError
        _fail(str(e))
    except OSError as e:  # writing OUT's lists (a full disk): worded by export
        _fail(e.strerror or str(e), code=1)
    typer.echo(summary.line())
    if summary.exported:  # with none, nothing was written (it said "-> labels.json" all the same, QA)
        typer.echo(f"  labels from {summary.labels_source} -> labels.json")
    for note in summary.notes:
        typer.echo(f"  note: {note}")
    for image_id, reason in list(summary.failed.items())[:20]:
        typer.echo(f"  failed {image_id!r}: {shown(reason)}")  # repr escapes the id
    if len(summary.failed) > 20:
        typer.echo(f"  ... and {len(summary.failed) - 20} more failed scene(s)")
    if summary.failed:
        raise typer.Exit(1)


@app.command("splits", short_help="Pointcept split files of the committed scenes (train/val).")
def splits_(
    root: str = typer.Argument(
        ...,
        metavar="ROOT",
        help="Output root (path or URL) of a run, or the run's config YAML (its output and storage_options).",
    ),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=ROOT_SET_HELP),
    val: float = typer.Option(
        None,
        "--val",
        min=0.0,
        max=0.999,
        help="Hold out this share of the scenes as splits/val.json (the rest: splits/train.json), chosen by "
        "each image id's hash: the same images on every rerun and in every root. Without it, the share of the "
        "root's last split (splits/share.json), else none; --val 0 writes all.json only.",
    ),
) -> None:
    """Write ROOT/splits/all.json (and train.json / val.json with --val): JSON lists of the committed
    scene folders, relative to ROOT, as Pointcept's DefaultDataset reads a split file. Train with
    data_root=ROOT, split="splits/train.json". Rerun it as the root grows; only committed scenes are
    listed (the folder of a killed, never-committed write is not)."""
    from pipeline.splits import write_splits

    try:
        root, storage_options = _output_root(root, set_)
        notes: list[str] = []
        written = write_splits(root, storage_options, val=val, notes=notes)
    except (FileNotFoundError, ConfigError, ValueError) as e:  # no run.json, a bad --val
        _fail(str(e))
    except OSError as e:  # a full disk (a bare "OSError: [Errno 28] ...", QA); the files before stay whole
        _fail(f"{root}: cannot write its split files ({e.strerror or e}); the ones there before are unchanged", 1)
    for line in notes:
        typer.echo(line, err=True)
    for name, n in written.items():
        typer.echo(f"{n:>9} scenes  {root.rstrip('/')}/{name}")
    split = f'split="splits/{"train" if "splits/train.json" in written else "all"}.json"'
    if "://" in root and not root.startswith("file://"):  # Pointcept reads data_root with os.path and np.load
        typer.echo(f"Pointcept reads local files: copy or mount {root} there, then data_root=THAT_FOLDER, {split}")
    else:
        # Absolute: a Pointcept config runs from its own working directory, not this one
        typer.echo(f'Pointcept: data_root="{os.path.abspath(root.removeprefix("file://"))}", {split}')


@app.command("report", short_help="Object heights per category vs typical sizes (quality).")
def report_(
    root: str = typer.Argument(
        ...,
        metavar="ROOT",
        help="Output root (path or URL) of a run, or the run's config YAML (its output and storage_options).",
    ),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=ROOT_SET_HELP),
    json_out: str = typer.Option(
        None, "--json", help="Also write the whole report (with histograms) as JSON, to this local file."
    ),
    max_scenes: int = typer.Option(
        20_000,
        "--max-scenes",
        min=0,
        help="Read objects from at most N scenes (a fixed sample spread over the root); 0 = every scene. "
        "Scene-level figures always cover every committed scene.",
    ),
    priors: Path = typer.Option(
        None,
        "--priors",
        help="Typical heights to compare with, JSON/YAML {category: [low, typical, high]} in metres, added to "
        "the built-in rough figures for COCO categories (pipeline/report.py) and replacing those of the same "
        "names (matched without case).",
    ),
    min_objects: int = typer.Option(
        5, "--min-objects", min=1, help="A category with fewer compared objects is flagged 'few'."
    ),
    include_cut_off: bool = typer.Option(
        False, "--include-cut-off", help="Also compare objects whose 2D box touches the image border."
    ),
    include_frustum: bool = typer.Option(
        False,
        "--include-frustum",
        help="Also compare the frustum boxes of boxes-only annotations (their heights are upper bounds: the "
        "frustum reaches the background behind the object).",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar while reading."),
) -> None:
    """Quality of a run without ground truth: lifted object heights per category against typical
    real-world heights (a wrong metric scale makes every category too tall or too short), and the
    distributions of camera height, calibration scale and residual over the committed scenes."""
    from pipeline.report import PRIORS, format_report, load_priors, report

    if json_out is not None:  # before the scenes are read, not after
        try:
            json_out = json_report_path(json_out)
        except ValueError as e:
            _fail(str(e))
    try:
        root, storage_options = _output_root(root, set_)
        # Added to the built-in table (QA: a file of a few categories took the comparison from all others)
        table = {**PRIORS, **load_priors(priors)} if priors is not None else None
        rep = report(
            root,
            storage_options=storage_options,
            max_scenes=max_scenes,
            priors=table,
            min_objects=min_objects,
            include_cut_off=include_cut_off,
            progress=progress,
            include_frustum=include_frustum,
        )
    except FileNotFoundError as e:
        _fail(f"no such file: {e.filename}" if e.filename else str(e))
    except (ConfigError, ValueError) as e:
        _fail(str(e))
    typer.echo(format_report(rep))
    if json_out is not None:
        written, why = write_json_report(json_out, json.dumps(rep, indent=1) + "\n")
        if why:
            _fail(f"--json {json_out}: the report could not be written there ({why}); it is in {written}")
        typer.echo(f"report written to {json_out}")


@app.command(short_help="Check a config and print it resolved, with its hash.")
def validate(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Run config YAML."),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=SET_HELP),
    strict: bool = typer.Option(
        False, "--strict", help="Exit 2 when a note says a local `lift3d run` would refuse the config or its root."
    ),
) -> None:
    """Check a config as `lift3d run` does before it starts (the source's local paths, the stages'
    columns against the source: a local manifest's rows are read, not its images) and print it
    resolved, with its hash; starts nothing and reads no images (a COCO JSON's contents are checked
    when a run or `lift3d index` reads it). What a local run on this machine would still refuse (a
    model stage's package missing here, or its hub model offline; its CPUs and GPUs for the stages'
    resources; a local output root of another config, or a folder with files of its own) is a note on
    stderr, not an error, as the config may be meant for a cluster or another root: --strict makes it
    one (exit 2)."""
    from pipeline.config import ManifestSource, check_columns, source_path_problems
    from pipeline.runner import (
        check_manifest_rows,
        local_cpus,
        local_gpus,
        local_resource_problems,
        local_root_problem,
        missing_backend_packages,
        offline_hub_models,
    )

    notes: list[str] = []
    try:
        cfg = load_config(config, set_)
        if problems := source_path_problems(cfg.source):
            raise ConfigError("invalid config:\n  " + "\n  ".join(problems))
        check_columns(cfg)  # what run refuses before anything starts (QA: validate passed it)
        if isinstance(cfg.source, ManifestSource) and "://" not in cfg.source.path:
            notes = check_manifest_rows(cfg)  # rows without `image`, a column no row has (QA: validate passed a typo)
    except (ConfigError, ValueError) as e:
        _fail(str(e))
    for note in notes:  # what a run says at its start (lines that are no JSON), said here
        typer.secho(note, fg="yellow", err=True)
    refused = False
    local = not (cfg.ray.address or os.environ.get("RAY_ADDRESS"))
    # as run checks: the offline look-up only where the packages are there (it imports huggingface_hub)
    if local and (missing := missing_backend_packages(cfg) or offline_hub_models(cfg)):
        # what a local run refuses before Ray starts (QA: validate passed the default config without
        # GeoCalib installed, and run refused it)
        typer.secho(
            "note: a local `lift3d run` of it would refuse it: its model stages cannot start here:\n  "
            + "\n  ".join(missing),
            fg="yellow",
            err=True,
        )
        refused = True
    if local and (problems := local_resource_problems(cfg)):
        # a note, not a refusal: the config may be meant for a cluster (`run --address`, `submit`)
        gpus = f", {local_gpus():g} GPUs" if local_gpus() != float("inf") else ""
        typer.secho(
            f"note: a local `lift3d run` of it on this machine ({local_cpus(cfg):g} CPUs{gpus}) would refuse it: "
            + "; ".join(problems),
            fg="yellow",
            err=True,
        )
        refused = True
    if problem := local_root_problem(cfg):  # QA: validate passed what run refused at once
        typer.secho(f"note: `lift3d run` of it would refuse its output root: {problem}", fg="yellow", err=True)
        refused = True
    from pipeline.storage import without_secrets

    doc = cfg.model_dump(mode="json")
    doc["storage_options"] = without_secrets(doc["storage_options"], mask="***")  # a terminal is shared too
    typer.echo(json.dumps(doc, indent=2))
    typer.echo(f"config hash: {config_hash(cfg)}")
    if strict and refused:
        raise typer.Exit(2)


@app.command("index", short_help="Stream a huge COCO JSON into Parquet shards, once.")
def index_(
    annotations: str = typer.Argument(..., metavar="ANNOTATIONS", help="COCO/Objects365 instances JSON (path or URL)."),
    images: str = typer.Option(..., "--images", help="Folder/URL the JSON's file_name entries are relative to."),
    out: str = typer.Option(..., "--out", help="Output folder/URL for index.json, categories.json, shard-*.parquet."),
    dataset: str = typer.Option(None, "--dataset", help="Image-id prefix (default: the JSON's file stem)."),
    shard_images: int = typer.Option(100_000, "--shard-images", help="Images per Parquet shard."),
) -> None:
    """Convert a huge COCO JSON into Parquet shards once (streaming, bounded memory); runs then use
    `source: {type: index, path: OUT}`. Object-store URLs read their credentials and endpoint from the
    environment (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL for an S3-compatible server):
    `index` takes no config."""
    from pipeline.coco_index import build_index
    from pipeline.runner import check_images_root
    from pipeline.sources import SourceError

    try:
        from pipeline.config import absolute_path

        # Before the JSON is read (minutes for Objects365): a run over the index would refuse it.
        check_images_root("--images", images, None)
        # The shards hold each image's path: absolute, so a run from any folder (or node) finds it.
        info = build_index(annotations, absolute_path(images), out, dataset=dataset, shard_images=shard_images)
    except (SourceError, ValueError, OSError) as e:
        # The same checks serve `source: {type: coco}`; here the JSON is this command's argument.
        _fail(str(e).replace("source.annotations: ", f"{annotations}: ", 1))
    from pipeline.coco_index import index_notes

    c = info["counts"]
    typer.echo(
        f"indexed {c['images']} images, {c['annotations']} annotations into {c['shards']} shard(s) at {out} "
        f"({c['error_rows']} rows with errors, {c['orphan_annotations']} annotations of unknown images)"
    )
    for note in index_notes(info, annotations):  # what a `coco` source says at a run's start, said here
        typer.secho(note, fg=typer.colors.YELLOW, err=True)


@app.command("eval", short_help="Errors against RGB-D ground truth (and --ablation).")
def eval_(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Run config YAML whose stages are evaluated."),
    gt: str = typer.Option(
        ..., "--gt", help="Ground truth: a local manifest file (JSONL/CSV/Parquet) or rgbd_manifest.json."
    ),
    out_json: str = typer.Option(None, "--json", help="Also write the full report as JSON, to this local file."),
    ablation: bool = typer.Option(False, "--ablation", help="Compare every fusion method (and trims) on the frames."),
    frames: list[str] = typer.Option(
        [], "--frames", metavar="GLOB", help="Only frames whose image_id matches this glob (repeatable)."
    ),
    set_: list[str] = typer.Option([], "--set", metavar="KEY=VALUE", help=SET_HELP),
) -> None:
    """Run the config's stages in process on frames with ground truth and report the errors.

    Exit status: 0 when every frame was evaluated; 1 when some frame failed (each is listed with its
    reason, the others are still reported), none was evaluated, or a model stage could not start;
    2 for a bad config, --gt manifest, --json path or a --frames glob no frame matches (nothing is
    evaluated; a --json file whose write fails only at the end, a full disk, goes to the temp folder
    and is named); 3 when eval itself crashed (a bug: the traceback is printed)."""
    from pipeline.eval import eval_command

    raise typer.Exit(eval_command(config, gt, out_json, ablation, set_, frames=frames))


@app.command(short_help="Versions, GPU, importable backends, kernel cache.")
def doctor() -> None:
    """Versions, GPU, which backends import, and whether `import pipeline` is this project."""
    import importlib
    import importlib.util

    from pipeline.runner import versions

    for k, v in versions().items():
        typer.echo(f"{k:>24}: {v}")
    problems = 0
    here = Path(__file__).resolve().parent
    spec = importlib.util.find_spec("pipeline")
    origin = Path(spec.origin).resolve().parent if spec and spec.origin else None
    if origin != here:
        problems += 1
        typer.secho(
            f"`import pipeline` resolves to {origin}, not lift3d's {here}: another package "
            "named `pipeline` (e.g. MoGe's dlr-pipeline) shadows ours — pip uninstall it",
            fg="red",
        )
    else:
        typer.echo(f"{'import pipeline':>24}: ok ({here})")
    try:
        import torch

        gpu = f"{torch.cuda.device_count()} CUDA device(s)" if torch.cuda.is_available() else "none (CPU only)"
    except ImportError:
        gpu = "torch not installed"
    typer.echo(f"{'gpu':>24}: {gpu}")
    problems += _check_kernels()
    from pipeline.depth_png import deflate_backend

    deflate = deflate_backend()
    note = "ISA-L" if deflate == "isal" else "the stdlib's zlib (pip install isal: ~4x faster depth.png writes)"
    typer.echo(f"{'depth.png deflate':>24}: {note}")
    from operators.stages.png import inflate_backend

    note = (
        "ISA-L inflate and lift3d's unfilter for 8-bit grey/RGB/RGBA and 16-bit grey PNGs, Pillow/OpenCV for the rest"
        if inflate_backend() == "isal"
        else "Pillow and OpenCV (pip install isal: ~2x faster PNG decodes)"
    )
    typer.echo(f"{'png decode':>24}: {note}")
    for mod, what in [("open3d", "open3d (needs libusb-1.0-0)"), ("s3fs", "s3:// output roots")]:
        typer.echo(f"{what:>24}: {_import_error(mod) or 'importable'}")
    from operators.backends.base import MODEL_BACKENDS, TEST_BACKENDS, backend_class, missing_packages
    from pipeline.config import BACKENDS

    # Every model backend by what it needs, as `run` looks it up before Ray starts (missing_packages),
    # then imported (a broken install is found here, not in each actor). QA: geocalib, which the
    # default config's gravity stage needs, was not mentioned, and `run` then refused to start.
    stages: dict[tuple[str, str], list[str]] = {}  # (name, class) -> the stages it serves
    for stage, table in MODEL_BACKENDS.items():
        for name, where in table.items():
            if name not in TEST_BACKENDS:
                stages.setdefault((name, where), []).append(stage)
    lines: dict[tuple[str, str], list[str]] = {}  # (name, state) -> stages: one line for hf's two classes alike
    for (name, _), used in stages.items():
        missing = missing_packages(used[0], {"backend": name})
        needs = [m for m, _ in getattr(backend_class(used[0], name), "REQUIRES", ())]
        state = missing[0] if missing else next(filter(None, map(_import_error, needs)), "ready")
        lines.setdefault((name, state), []).extend(used)
    for (name, state), used in lines.items():
        typer.echo(f"{name + ' backend':>24}: {state} ({', '.join(used)})")
    for stage, names in BACKENDS.items():
        shown = [n for n in names if n not in TEST_BACKENDS]
        typer.echo(f"{'backends ' + stage:>24}: {', '.join(shown) or '(none yet)'}")
    if problems:
        raise typer.Exit(1)


def _import_error(module: str) -> str | None:
    """Why `module` does not import here (its error verbatim), or None when it does."""
    import importlib

    try:
        importlib.import_module(module)
    except Exception as e:  # noqa: BLE001 - doctor reports any import failure verbatim
        what = "is not installed" if isinstance(e, ModuleNotFoundError) and e.name == module else "does not import"
        return f"{module} {what} ({type(e).__name__}: {str(e)[:80]})"
    return None


def _check_kernels() -> int:
    """Compile (first time on this machine) or load the lifting stage's numba kernels on a tiny
    synthetic scene, and say where their cache lives. Returns 1 on failure."""
    import time

    t = time.perf_counter()
    try:
        import numpy as np

        from operators.geometry import kernels
        from operators.stages.lift import LiftStage
        from pipeline.bench import lift_batch, lift_scene

        # The bench's scene through the stage, with masks and with boxes only: every kernel a run
        # calls, with a run's argument types (the 3D boxes' alone took ~16 s to compile).
        s = lift_scene()
        stage = LiftStage(categories=s.categories)
        for anns in (s.coco_annotations(), s.coco_annotations(boxes_only=True)):
            stage.lift_row(lift_batch(s, anns), 0)
        no_gravity = lift_batch(s, None)  # the floor_plane path's kernels (the floor's refit on all points)
        no_gravity["g_cam"][0] = np.full(3, np.nan)
        stage.lift_row(no_gravity, 0)
        from operators.stages.png import decode_png
        from pipeline.depth_png import encode_depth_png

        decode_png(encode_depth_png(np.arange(12, dtype=np.uint16).reshape(3, 4)))  # the PNG unfilter's kernel
        cache = kernels.lift_points._cache._cache_path
    except Exception as e:  # noqa: BLE001 - doctor reports any failure verbatim
        typer.secho(f"{'lifting kernels':>24}: FAILED ({type(e).__name__}: {str(e)[:120]})", fg="red")
        return 1
    typer.echo(f"{'lifting kernels':>24}: ready in {time.perf_counter() - t:.1f} s (numba cache: {cache})")
    return 0


@app.command(short_help="Lift synthetic scenes with known answers; no weights.")
def demo(
    n: int = typer.Option(8, "--n", min=1, help="Synthetic scenes to render."),
    out: Path = typer.Option(
        Path("demo_out"),
        "--out",
        help="Folder for the demo's data and outputs: a new or empty folder, or one an earlier demo made "
        "(whose data/, lifted/ and exports of lifted/ are replaced; anything else there is kept); any other "
        "folder is refused.",
    ),
) -> None:
    """Render synthetic scenes with known answers, lift them, and compare heights to the truth."""
    import shutil

    from pipeline.config import RunConfig
    from pipeline.demo import demo_config, height_report, split_fraction, write_demo_data

    marker = out / DEMO_MARKER
    if out.exists() and not out.is_dir():
        _fail(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (marker.is_file() or _old_demo_folder(out)):
            _fail(f"--out {out} is a folder the demo did not make and it is not empty: pick a new or empty folder")
        # Only what the demo wrote, and the exports of the lifted/ it replaces: kept, they refused the
        # export command the demo prints (another root's export, QA). A user's notes stay.
        for name in ("data", "lifted", *_exports_of(out / "lifted", out)):
            shutil.rmtree(out / name, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text("made by `lift3d demo`, which replaces its data/, lifted/ and their exports on its next run\n")
    data = out / "data"
    write_demo_data(data, n=n)
    cfg = RunConfig.model_validate(demo_config(data, out / "lifted"))
    _quiet_ray_data()
    import ray

    ray_was_up = ray.is_initialized()
    # As `run` ends: a Ctrl-C said in one line (it printed ~70 lines of Ray's threads' tracebacks), Ray
    # stopped here with signals held, not in an atexit hook.
    summary = _run_worded(cfg, f"lift3d status {cfg.output}", f"`lift3d demo --out {out}` again starts it over")
    with _held_signals(1 if summary.failed else 0) as held:
        typer.echo(summary.line())
        for reason, k in summary.failures.most_common(10):
            typer.echo(f"  failed ×{k}: {shown(reason)}")
        sys.stdout.flush()
        if not ray_was_up:
            _quiet_shutdown()
            held.rearm()
    rows = height_report(str(out / "lifted"), data / "truth.json")
    if rows:
        whole = [r for r in rows if r["whole"]]

        def pct(rs: list[dict]) -> str:
            e = sorted(abs(r["height_m"] - r["true_height_m"]) / r["true_height_m"] for r in rs)
            return f"median {100 * e[len(e) // 2]:.1f} %, max {100 * e[-1]:.1f} %" if e else "n/a"

        cam = sorted(abs(r["camera_height_m"] - r["true_camera_height_m"]) for r in rows if r["camera_height_m"])
        typer.echo(
            f"\nobject heights, lifted vs true: {len(whole)} objects seen whole: {pct(whole)}; "
            f"all {len(rows)} objects: {pct(rows)}"
        )
        typer.echo("(an object cut by the image border or hidden behind another is measured by its visible part)")
        if cam:
            typer.echo(f"camera height error: median {1000 * cam[len(cam) // 2]:.0f} mm")
        typer.echo(f"{'category':>14} {'lifted m':>9} {'true m':>7}  seen whole")
        for r in rows[:12]:
            typer.echo(
                f"{r['category']:>14} {r['height_m']:9.3f} {r['true_height_m']:7.3f}  {'yes' if r['whole'] else 'no'}"
            )
        if len(rows) > 12:
            typer.echo(f"{'':>14} ... {len(rows) - 12} more objects (the first 12 of {len(rows)} are shown)")
    lifted = [json.loads(line)["image_id"] for line in (data / "frames.jsonl").read_text().splitlines() if line]
    val = "" if (v := split_fraction(lifted)) is None else f" --val {v}"
    typer.echo(
        f"\nscenes (Pointcept layout: coord/color/normal/segment/instance.npy, depth.png, camera.json, "
        f"objects.json) are under {out / 'lifted' / 'scenes'}; `lift3d status {out / 'lifted'}` counts them, "
        f"`lift3d report {out / 'lifted'}` compares their object heights with typical sizes, "
        f"`lift3d splits {out / 'lifted'}{val}` writes the split files Pointcept reads them by, and "
        f"`lift3d export {out / 'lifted'} --format ll3da --out {out / 'll3da'}` rewrites them for LL3DA (or tgnn)."
    )
    typer.echo(
        "Photos need model weights: on a machine with internet, `lift3d run configs/default.yaml "
        "--set source.path=YOUR_FOLDER --set output=out/photos` downloads them on first use."
    )
    if summary.failed:
        raise typer.Exit(1)


def main() -> None:
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
