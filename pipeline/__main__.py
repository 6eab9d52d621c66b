"""`lift3d` (the console script) and `python -m pipeline`: the command line, with a Ctrl-C during
its second of imports (numba, pyarrow, pydantic), or while typer builds the commands from their
signatures, ending like one during a run, without a traceback."""

from __future__ import annotations

import sys


def _interrupted() -> None:
    sys.stderr.write("interrupted before the run started; nothing was lifted\n")
    raise SystemExit(130) from None


def main() -> None:
    try:
        from pipeline.cli import main as cli_main
    except KeyboardInterrupt:
        _interrupted()
    try:
        cli_main()
    except KeyboardInterrupt:  # before a command ran: inside one, the command group answers it
        _interrupted()


if __name__ == "__main__":
    main()
