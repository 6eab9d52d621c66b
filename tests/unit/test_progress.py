"""Progress of long commands: a plain line off a terminal (logs, `lift3d submit`'s streamed job
log, where a rich bar drew nothing until the end), and a rate that leaves out the warm-up."""

import time

from pipeline import progress
from pipeline.progress import _Rate, progress_bar


def test_the_rate_counts_from_the_first_results():
    r = _Rate()
    assert r.per_s(0, 50.0) is None  # Ray starting, models loading
    assert r.per_s(8, 100.0) is None  # the first write task's 8 images start the clock
    assert r.per_s(16, 102.0) == 4.0  # not 16 / 52 s
    assert r.per_s(16, 102.0) == 4.0


def test_off_a_terminal_the_bar_is_lines_at_the_start_every_while_and_the_end(capsys, monkeypatch):
    monkeypatch.setattr(progress, "PLAIN_EVERY_S", 0.0)
    p, task = progress_bar("lifting", "img", 10)
    p.update(task, advance=4, ok=4, failed=0)
    time.sleep(0.05)
    p.update(task, advance=4, ok=7, failed=1)
    p.stop()
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "lifting: starting"
    assert lines[1] == "lifting: 4/10 img, ok 4 failed 0, ETA -:--:--"
    assert lines[2].startswith("lifting: 8/10 img, ok 7 failed 1, ") and " img/s, ETA 0:00:0" in lines[2]
    assert lines[3].startswith("lifting: 8/10 img, ok 7 failed 1, ") and lines[3].endswith(" s")
    assert "ETA" not in lines[3]


def test_lines_come_at_most_every_interval(capsys, monkeypatch):
    monkeypatch.setattr(progress, "PLAIN_EVERY_S", 3600.0)
    p, task = progress_bar("exporting", "scenes", 100, counts=False)
    for _ in range(50):
        p.update(task, advance=1)
    p.stop()
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "exporting: starting" and len(lines) == 2 and lines[1].startswith("exporting: 50/100 scenes")


def test_the_last_line_gives_the_rate_over_its_own_time(capsys, monkeypatch):
    """A 40-image demo printed `40/40 img, ok 40 failed 0, 12.1 img/s in 60 s`: the rate from the
    first results, its three groups of results two close together, beside the whole time (QA). The
    last line's rate is now done / its time, as "N in T s" reads; the ETA lines keep the other."""
    now = [0.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(progress, "PLAIN_EVERY_S", 3600.0)
    p, task = progress_bar("lifting", "img", 40)
    now[0] = 58.0
    p.update(task, advance=16, ok=16, failed=0)  # Ray started, models loaded: the first group
    now[0] = 60.0
    p.update(task, advance=24, ok=40, failed=0)
    p.stop()
    last = capsys.readouterr().err.splitlines()[-1]
    assert last == "lifting: 40/40 img, ok 40 failed 0, 0.7 img/s in 60 s", last


def test_a_finished_bar_on_a_terminal_shows_the_same(monkeypatch):
    import rich.console

    monkeypatch.setattr(rich.console.Console, "is_terminal", property(lambda self: True))
    p, task = progress_bar("lifting", "img", 4)
    p.update(task, advance=4, ok=4, failed=0)
    p.stop()
    t = p.tasks[0]
    rate_column = p.columns[-1]
    assert str(rate_column.render(t)) == f"{4 / t.finished_time:.1f} img/s in {t.finished_time:.0f} s"
