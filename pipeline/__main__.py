"""`lift3d` (the console script) and `python -m pipeline`: the command line, with a Ctrl-C during
its second of imports (numba, pyarrow, pydantic), or while typer builds the commands from their
signatures, ending like one during a run, without a traceback."""

from __future__ import annotations

import os
import sys

from pipeline import interrupts


def _interrupted() -> None:
    sys.stderr.write("interrupted before the run started; nothing was lifted\n")
    _exit_130()


def _exit_130() -> None:
    # Nothing has started but imports, some of them half done: an exit through the interpreter's
    # finalisation (their atexit hooks) ended with the process killed by SIGINT (exit -2) in CI.
    sys.stderr.flush()
    sys.stdout.flush()
    os._exit(130)


def main() -> None:
    interrupts.install()
    try:
        from pipeline.cli import main as cli_main

        interrupts.raise_if_swallowed()
    except KeyboardInterrupt:
        _interrupted()
    try:
        cli_main()
    except KeyboardInterrupt:  # before a command ran: inside one, the command group answers it
        _interrupted()
    except SystemExit as e:
        if e.code == 130 and interrupts.exit_without_finalising:
            _exit_130()
        raise


if __name__ == "__main__":
    main()
