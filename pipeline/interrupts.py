"""Ctrl-C (or SIGTERM) while the command line starts (imports, the config, planning), before a run
installs its own handlers (runner.run).

Python raises a SIGINT's KeyboardInterrupt wherever the main thread is; inside a callback Python
calls for itself (an import lock's, a weakref's) it is printed as "Exception ignored" and lost, and
the run went on and exited 0 (QA: 1 of 25 Ctrl-Cs a second in). The handler here remembers the
signal, so the command raises it again before the run starts.
"""

from __future__ import annotations

import signal

_seen = False
exit_without_finalising = False
"""Set by a command that stopped on Ctrl-C before it started anything (pipeline/__main__.py reads it)."""
command_process = False
"""True in the process of the command line (`lift3d`, `python -m pipeline`: install ran), whose exit
follows its command; False where a caller runs a command in its own process (tests, a notebook)."""


def _handler(signum, frame) -> None:
    global _seen
    _seen = True
    raise KeyboardInterrupt


def install() -> None:
    """Take over SIGINT from Python's default handler, and SIGTERM from the OS default, so that either
    before a run ends the command as a Ctrl-C does (a SIGTERM in the first second, while the command
    imported, ended it with 143 and no word, QA); handlers the user or a shell set are left alone."""
    global command_process
    command_process = True
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _handler)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _handler)


def signalled() -> bool:
    """Whether a SIGINT or SIGTERM reached the handler here. An exception raised after it is the
    interrupt's doing: pydantic-core turned one that landed while ray.data built its pydantic models
    into a SchemaError ("... KeyboardInterrupt"), and the command reported a bug (exit 3, CI)."""
    return _seen


def raise_if_swallowed() -> None:
    """KeyboardInterrupt when a SIGINT came and its exception was lost on the way."""
    if _seen:
        raise KeyboardInterrupt
