"""`lift3d` (the console script) and `python -m pipeline`: the command line, with a Ctrl-C during
its second of imports (numba, pyarrow, pydantic) ending like one during a run, without a traceback."""

from __future__ import annotations

import sys


def main() -> None:
    try:
        from pipeline.cli import main as cli_main
    except KeyboardInterrupt:
        sys.stderr.write("interrupted before the run started; nothing was lifted\n")
        raise SystemExit(130) from None
    cli_main()


if __name__ == "__main__":
    main()
