"""The live progress bars of long commands (run, export, report): one look, one rate rule."""

from __future__ import annotations


def progress_bar(label: str, unit: str, total: int, counts: bool = True):
    """A started rich progress bar; returns (progress, task). Its rate is items over the time since
    it started: results arrive in groups (a write task's rows_per_block images at a time), and rich's
    speed between two updates then reads several times too high. counts: show the `ok` / `failed`
    fields (update them with ``progress.update(task, advance=n, ok=..., failed=...)``)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    class Rate(TextColumn):
        def render(self, task):
            elapsed = task.finished_time if task.finished else task.elapsed
            if not task.completed or not elapsed:
                return super().render(task)
            return f"{task.completed / elapsed:.1f} {unit}/s"

    columns = [TextColumn(label), BarColumn(), MofNCompleteColumn(), Rate("")]
    if counts:
        columns.append(TextColumn("ok {task.fields[ok]} failed {task.fields[failed]}"))
    p = Progress(*columns, TimeRemainingColumn(), transient=False)
    task = p.add_task(label, total=total, ok=0, failed=0)
    p.start()
    return p, task
