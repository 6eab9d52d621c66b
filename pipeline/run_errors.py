"""One line for the exceptions that end a run: a model stage that cannot start, an object-store
failure, an OSError a Ray task raised. The command line prints these lines, and the run's journal
records the same (`lift3d status` showed Ray's wrapper, "ActorDiedError: The actor died because of
an error raised in its creation task", where the run had printed the cause; QA)."""

from __future__ import annotations

import re

from pipeline.storage import STORE_MODULES

CONTROLS = str.maketrans(
    {
        **{c: f"\\x{c:02x}" for c in (*range(0x20), 0x7F, *range(0x80, 0xA0))},
        **{ord("\t"): "\\t", ord("\n"): "\\n", ord("\r"): "\\r"},
    }
)
"""str.translate's table that writes a text's control characters out: \\t, \\n, \\r, \\xNN (a reason may
quote a file name holding any of them)."""


def shown(text: object) -> str:
    """A reason in a line of its own: its control characters written out (CONTROLS), so that one line
    stays one line and a name's escape codes reach no terminal (QA)."""
    return str(text).translate(CONTROLS)


class Unreachable(ConnectionError):
    """A Ray cluster that cannot be reached or used, said in lift3d's words: the command prints the
    message alone, exit 1 (it read "ConnectionError: cannot reach a Ray cluster at ...")."""


STORE_HINT = (
    "S3: credentials from AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY, ~/.aws or an instance role, or the "
    "config's storage_options {key, secret}; an S3-compatible server also needs AWS_ENDPOINT_URL or "
    "storage_options.client_kwargs.endpoint_url (for status/report/export, pass the run's config YAML)"
)


def storage_error(e: BaseException) -> str | None:
    """One line for an object-store failure (no credentials, endpoint unreachable, access denied):
    botocore's and the fsspec backends' exceptions are not OSError, so they escaped every command as
    a 100-line traceback, and s3fs's PermissionError('Forbidden') named no cause. None for any
    other exception."""
    stores = {m.split(".")[0] for m in STORE_MODULES}
    # The explicit chain only: s3fs's PermissionError raised from botocore's ClientError; a Ray
    # task's error (RayTaskError.cause) when a write task met it during a run. Not __context__: a
    # bug raised while handling a store error must keep its traceback.
    chain, x = [], e
    while x is not None and len(chain) < 8:
        chain.append(x)
        x = getattr(x, "cause", None) or x.__cause__
    found = next((x for x in chain if (type(x).__module__ or "").split(".")[0] in stores), None)
    if found is None:
        remote = next((t for x in chain if (t := _remote_store_error(x))), None)
        if remote is None:
            return None
        name, text = remote
    else:
        shown = e if isinstance(e, OSError) else found  # s3fs's own message ("Forbidden"), else botocore's
        name, text = type(shown).__name__, (str(shown).strip().splitlines() or [""])[0]
    during = "; committed images are kept, rerun to resume" if found is None or shown is not e else ""
    hint = STORE_HINT
    if "bucket does not exist" in text or "NoSuchBucket" in text:  # the error names no bucket
        hint = "the bucket of the output root or of a source URL: check its name, or create it"
    return f"object store error: {name}: {text}{during} ({hint})"


_STORES_RE = "|".join(re.escape(m) for m in STORE_MODULES)
_REMOTE_LINE = re.compile(rf"^(?:{_STORES_RE})[\w.]*\.(\w+): (.*)$")


_UNAVAILABLE = re.compile(r"^(?:[\w.]*\.)?BackendUnavailable: ")


def model_load_error(e: BaseException) -> str | None:
    """The message of a BackendUnavailable (a model stage's package or weights missing) that stopped
    a run, or None. A model actor raises it in its constructor; the driver gets Ray's ActorDiedError
    (or a task error) whose text holds the actor's traceback: a run offline ended with ~190 lines of
    tracebacks, the one line that says what to do buried in them (QA)."""
    from operators.backends.base import BackendUnavailable

    seen, x = 0, e
    while x is not None and seen < 8:
        if isinstance(x, BackendUnavailable):
            return str(x).strip()
        lines = (getattr(x, "traceback_str", None) or str(x)).splitlines()
        starts = [i for i, line in enumerate(lines) if _UNAVAILABLE.match(line.strip())]
        if starts:  # the last one; its message may span lines (transformers' offline error does)
            rest = [_UNAVAILABLE.sub("", lines[starts[-1]].strip())]
            for line in lines[starts[-1] + 1 :]:
                if not line.strip() or line.startswith(("Traceback", "During handling", "The above")):
                    break
                rest.append(line.strip())
            return " ".join(rest)
        seen, x = seen + 1, getattr(x, "cause", None) or x.__cause__ or x.__context__
    return None


def _remote_store_error(e: BaseException) -> tuple[str, str] | None:
    """(type name, message) of the last object-store exception in a Ray task error's traceback text.
    Ray Data wraps a task's exception in a UserCodeException, whose cause does not survive pickling
    to the driver: only the task's traceback text still names it (`botocore.exceptions.X: message`)."""
    m = _last_traceback_match(e, _REMOTE_LINE)
    return (m.group(1), m.group(2).strip()) if m else None


def _last_traceback_match(e: BaseException, pattern: re.Pattern) -> re.Match | None:
    """The last line of a Ray task error's traceback text that `pattern` matches; None for any other
    exception (the driver's own keep their traceback) or when no line matches."""
    if type(e).__module__ != "ray.exceptions":
        return None
    found = None
    for line in (getattr(e, "traceback_str", None) or str(e)).splitlines():
        found = pattern.match(line.strip()) or found
    return found


_STRAY_LINE = re.compile(r"^(?:[\w.]+\.)?StrayDeaths: (.*)$")


def stray_deaths(e: BaseException) -> str | None:
    """The message of the crashes.StrayDeaths a task raised (its worker kept dying with no image in
    flight), or None: it read as a bug of lift3d, a traceback and exit 3, its advice buried in it."""
    from pipeline.crashes import StrayDeaths  # here: the CLI's import stays free of pyarrow

    if isinstance(e, StrayDeaths):
        return str(e)
    m = _last_traceback_match(e, _STRAY_LINE)
    return m.group(1).strip() if m else None


def ray_died(e: BaseException) -> str | None:
    """The line for a run whose Ray itself failed under it: this machine's raylet died (the OOM killer,
    a memory limit). It read as a bug of lift3d, exit 3 (QA). None for any other error."""
    if type(e).__name__ in ("LocalRayletDiedError", "NodeDiedError") and type(e).__module__.startswith("ray"):
        return (
            f"Ray's raylet on this machine died under the run ({type(e).__name__}): short of memory (the OOM "
            "killer, a `ulimit -v`, a container's limit)? Its log: /tmp/ray/session_latest/logs/raylet.out"
        )
    return None


_OS_ERROR_LINE = re.compile(r"^((?:[\w.]+\.)?\w+): (\[Errno (\d+)\] .*)$")


def task_os_error(e: BaseException) -> tuple[str, int] | None:
    """(one line, errno) of the OSError a Ray task raised that ended a run: the output root full
    (runner.OutputFull), unwritable, gone. Ray Data wraps it in a UserCodeException whose cause does not
    survive pickling: only the task's traceback text still names it. None for any other error (a bug
    keeps its traceback) and for object-store errors (storage_error words those)."""
    m = _last_traceback_match(e, _OS_ERROR_LINE)
    return (f"{m.group(1).rsplit('.', 1)[-1]}: {m.group(2).strip()}", int(m.group(3))) if m else None
