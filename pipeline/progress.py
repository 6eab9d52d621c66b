"""The live progress bars of long commands (run, export, report): one look, one rate rule.

On a terminal it is a rich bar. Elsewhere (a log file, `nohup`, a Ray job's log that `lift3d
submit` streams) a bar never draws until it ends, so it is a plain line instead, printed at the
start, at most every PLAIN_EVERY_S seconds while items arrive, and at the end.
"""

from __future__ import annotations

import sys
import time

PLAIN_EVERY_S = 60.0


class _Rate:
    """Items per second since the first items arrived: Ray's start and a model's load take the
    first minute of a run, which a rate over the whole time counted as slowness. Results arrive in
    groups (a write task's rows_per_block images at a time), so the first group only starts the
    clock."""

    def __init__(self) -> None:
        self.t0: float | None = None
        self.n0 = 0

    def per_s(self, completed: float, now: float) -> float | None:
        if self.t0 is None:
            if completed > 0:
                self.t0, self.n0 = now, completed
            return None
        if completed <= self.n0 or now <= self.t0:
            return None
        return (completed - self.n0) / (now - self.t0)


def _eta(rate: float | None, left: float) -> str:
    if not rate:
        return "-:--:--"
    s = int(left / rate)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class _Plain:
    """The bar's interface (update, stop) as lines of text on stderr."""

    def __init__(self, label: str, unit: str, total: int, counts: bool):
        self.label, self.unit, self.total, self.counts = label, unit, total, counts
        self.done = 0
        self.fields = {"ok": 0, "failed": 0}
        self.rate = _Rate()
        self.started = self.last = time.monotonic()
        self._print("starting")

    def update(self, _task, advance: float = 0, **fields) -> None:
        self.done += advance
        self.fields.update(fields)
        now = time.monotonic()
        per_s = self.rate.per_s(self.done, now)
        if now - self.last >= PLAIN_EVERY_S:
            self.last = now
            self._print(self._state(per_s))

    def stop(self) -> None:
        # The last line's rate is over the bar's whole time, as "N in T s" reads: the rate from the
        # first results (for the ETA) was 12.1 img/s beside "40/40 img ... in 60 s" in a 40-image
        # demo, its results having come in three groups, two close together (QA).
        took = time.monotonic() - self.started
        self._print(self._state(self.done / took if took > 0 and self.done else None, final=True, took=took))

    def _state(self, per_s: float | None, final: bool = False, took: float = 0.0) -> str:
        counts = f", ok {self.fields['ok']} failed {self.fields['failed']}" if self.counts else ""
        rate = f", {per_s:.1f} {self.unit}/s" if per_s else ""
        eta = "" if final else f", ETA {_eta(per_s, self.total - self.done)}"
        took_text = f" in {took:.0f} s" if final else ""
        return f"{int(self.done)}/{self.total} {self.unit}{counts}{rate}{eta}{took_text}"

    def _print(self, state: str) -> None:
        print(f"{self.label}: {state}", file=sys.stderr, flush=True)


def progress_bar(label: str, unit: str, total: int, counts: bool = True):
    """A started progress display; returns (progress, task): update it with
    ``progress.update(task, advance=n, ok=..., failed=...)``, end it with ``progress.stop()``.
    counts: show the `ok` / `failed` fields. The rate and ETA count from the first items (_Rate)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
    from rich.text import Text

    if not Console(stderr=False).is_terminal:
        return _Plain(label, unit, total, counts), 0
    rate = _Rate()

    class Rate(TextColumn):
        def render(self, task):
            if task.finished and task.finished_time:  # over the whole time, as _Plain's last line
                return Text(f"{task.completed / task.finished_time:.1f} {unit}/s in {task.finished_time:.0f} s")
            per_s = rate.per_s(task.completed, time.monotonic())
            left = task.total - task.completed if task.total is not None else 0
            text = f"{per_s:.1f} {unit}/s " if per_s else ""
            return super().render(task) if task.finished and not per_s else f"{text}ETA {_eta(per_s, left)}"

    columns = [TextColumn(label), BarColumn(), MofNCompleteColumn()]
    if counts:
        columns.append(TextColumn("ok {task.fields[ok]} failed {task.fields[failed]}"))
    columns.append(Rate(""))
    p = Progress(*columns, transient=False)
    task = p.add_task(label, total=total, ok=0, failed=0)
    p.start()
    return p, task
