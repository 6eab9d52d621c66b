"""What every stage shares: the batch contract, per-row errors and provenance.

A batch is a dict of equal-length numpy arrays, one row per image (Ray Data's "numpy" batch
format). Per-image maps vary in size, so they travel as object arrays of arrays. A row whose
`error` is non-empty has failed: later stages pass it through untouched and the writer records
the reason in the commit log.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable, Iterable

import numpy as np

from operators.geometry.errors import GeometryError

_log = logging.getLogger(__name__)

# Placeholders keep every column's element shape rank constant across rows, failed ones included.
PLACEHOLDER = {
    "image": lambda: np.zeros((1, 1, 3), np.uint8),
    "K": lambda: np.zeros((3, 3), np.float64),
    "g_cam": lambda: np.zeros(3, np.float64),
    "depth_metric": lambda: np.zeros((1, 1), np.float32),
    "depth_rel": lambda: np.zeros((1, 1), np.float32),
    "valid_metric": lambda: np.zeros((1, 1), bool),
    "valid_rel": lambda: np.zeros((1, 1), bool),
}


class RowError(Exception):
    """A failure confined to one image; its message becomes the row's `error`."""


def unexpected_reason(stage: str, e: BaseException) -> str:
    """The row error of an exception no rule foresaw (not a RowError or GeometryError):
    `stage: unexpected TypeName: message`, the type qualified by its module unless a builtin
    (`cv2.error`, `numpy.linalg.LinAlgError`). The word is the mark `is_unexpected` reads; the
    expected reasons (`stage: message`) never begin with it."""
    t = type(e)
    name = t.__qualname__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__qualname__}"
    return f"{stage}: unexpected {name}: {e}"


_UNEXPECTED = re.compile(r"[^\s:]+: unexpected ")


def is_unexpected(reason: str | None) -> bool:
    """Whether a row error is an unexpected_reason: a bug, a broken model or device, a full disk, rather
    than the image's own fault (a missing or corrupt file, no valid depth)."""
    return bool(_UNEXPECTED.match(reason or ""))


def num_rows(batch: dict) -> int:
    return len(next(iter(batch.values()))) if batch else 0


def require(batch: dict, columns: Iterable[str], stage: str) -> None:
    """Raise a KeyError naming the missing columns (a wiring bug, not a per-image failure)."""
    missing = [c for c in columns if c not in batch]
    if missing:
        raise KeyError(f"{stage}: batch lacks column(s) {missing}; present: {sorted(batch)}")


def errors_of(batch: dict) -> np.ndarray:
    n = num_rows(batch)
    if "error" not in batch:
        batch["error"] = np.array([""] * n, dtype=object)
    return batch["error"]


def meta_of(batch: dict, i: int) -> dict:
    """The row's source metadata (manifest columns) as a dict."""
    raw = batch.get("meta")
    if raw is None or not raw[i]:
        return {}
    return json.loads(raw[i])


def object_column(values: list) -> np.ndarray:
    out = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        out[i] = v
    return out


def add_provenance(batch: dict, stage: str, record: dict) -> None:
    """Merge one stage's provenance record into each row's `provenance` JSON."""
    n = num_rows(batch)
    prev = batch.get("provenance")
    out = []
    for i in range(n):
        p = json.loads(prev[i]) if prev is not None and prev[i] else {}
        p[stage] = record
        out.append(json.dumps(p, sort_keys=True))
    batch["provenance"] = np.array(out, dtype=object)


def map_rows(batch: dict, outputs: dict[str, Callable[[], object]], fn: Callable[[int], dict], stage: str) -> dict:
    """Run `fn(i) -> {column: value}` on every live row; failures become that row's error.

    outputs: the columns fn fills, with their placeholder factory for failed rows. A GeometryError
    or RowError is a per-image failure with its message. Any other exception is still confined to
    its image, named with its type (and logged with its traceback): one input that reaches a
    case the code did not foresee must not stop, on every rerun, a job of a million images.
    MemoryError and ImportError are the process's, not the image's: they propagate.
    """
    errs = errors_of(batch)
    cols: dict[str, list] = {c: [] for c in outputs}
    for i in range(num_rows(batch)):
        vals = None
        if not errs[i]:
            try:
                vals = fn(i)
            except (GeometryError, RowError) as e:
                errs[i] = f"{stage}: {e}"
            except (MemoryError, ImportError):
                raise  # the process, not the image: every row would fail the same way
            except Exception as e:  # noqa: BLE001 — see the docstring
                _log.exception("%s: unexpected error on row %d", stage, i)
                errs[i] = unexpected_reason(stage, e)
        for c, make in outputs.items():
            cols[c].append(vals[c] if vals is not None else make())
    for c, v in cols.items():
        batch[c] = object_column(v)
    return batch


# ----------------------------------------------------------------- option checks (config load)
def number_option(lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False):
    """A check of an option's value at config load (None: fine, else what is wrong): a real number
    within the bounds (None: unbounded)."""

    def check(v: object) -> str | None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            return f"must be a number, got {v!r}"
        low_bad = lo is not None and (v <= lo if lo_open else v < lo)
        high_bad = hi is not None and (v >= hi if hi_open else v > hi)
        if low_bad or high_bad:
            left = "(-inf" if lo is None else f"{'(' if lo_open else '['}{lo:g}"
            right = "inf)" if hi is None else f"{hi:g}{')' if hi_open else ']'}"
            return f"must be in {left}, {right}, got {v!r}"
        return None

    return check


def whole_number_option(lo: int = 1):
    """A check that an option is a whole number >= lo (a float such as 518.0 counts)."""

    def check(v: object) -> str | None:
        whole = isinstance(v, int) or (isinstance(v, float) and v.is_integer())
        return None if whole and not isinstance(v, bool) and v >= lo else f"must be a whole number >= {lo}, got {v!r}"

    return check


def choice_option(*allowed: str):
    """A check that an option is one of `allowed`."""

    def check(v: object) -> str | None:
        return None if v in allowed else f"must be one of {', '.join(map(repr, allowed))}, got {v!r}"

    return check


def parsed_option(parse):
    """A check that `parse(value)` accepts the option (its error is the message)."""

    def check(v: object) -> str | None:
        try:
            parse(v)
        except (GeometryError, RowError, TypeError, ValueError) as e:
            return str(e)
        return None

    return check
