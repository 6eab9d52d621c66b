"""pipeline/heap.py: with ray.heap_keep_mib the next image's arrays come from the heap, not fresh
mappings faulted in page by page. Each check runs in a fresh interpreter: the setting is the
process's for good (glibc has no way back to its adaptive threshold)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline import heap
from pipeline.config import RayConfig

REPO = Path(__file__).resolve().parents[2]

# A 96 MiB array allocated, written and freed twice in a fresh process: how much of it stays resident
# after the first free, and the page faults of the second.
TWICE = """
import json, resource, sys
import numpy as np
from pipeline import heap
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096
set_to = heap.keep_freed(int(sys.argv[1]))
def image():
    a = np.empty(96 << 20, np.uint8)
    a[:] = 1  # touched, as the lift's arrays are
    del a
r0 = rss()
image()
kept = rss() - r0
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
image()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
print(json.dumps({"set": set_to, "kept_mib": kept / 2**20, "faults": faults}))
"""


def _twice(mib: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", TWICE, str(mib)], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt; RSS from /proc")
def test_a_kept_heap_holds_a_freed_array_and_serves_the_next_without_page_faults():
    defaults, kept = _twice(0), _twice(RayConfig().heap_keep_mib)
    assert defaults["set"] is False and kept["set"] is True
    # glibc's defaults unmap the freed array (its next one is faulted in again: 24 576 pages of 4 KiB,
    # fewer where numpy's arrays get huge pages); the kept heap holds it and faults nothing in.
    assert defaults["kept_mib"] < 8 and defaults["faults"] > 40, defaults
    assert kept["kept_mib"] > 90 and kept["faults"] < 20, kept


def test_keep_freed_checks_its_value_and_zero_leaves_the_defaults():
    assert heap.keep_freed(0) is False  # nothing set in this process
    for bad in (-1, heap.MAX_MIB + 1):
        with pytest.raises(ValueError, match="heap_keep_mib must be in"):
            heap.keep_freed(bad)
    with pytest.raises(ValueError):
        RayConfig(heap_keep_mib=heap.MAX_MIB + 1)
    assert RayConfig().heap_keep_mib == 1024


STEPS = """
import json, sys
from pipeline import heap, runner
out = runner._run_steps({"image_id": ["a"]}, [], heap_keep_mib=int(sys.argv[1]))
print(json.dumps({"rows": out["image_id"], "set": heap._set}))
"""


def test_the_task_steps_set_the_worker_s_heap_from_the_run_s_config(tmp_path):
    """runner._run_steps (every task-step group of a job) sets it in its worker process; build_dataset
    passes ray.heap_keep_mib to it and to the model actors (recorded without Ray)."""
    for mib, want in ((512, 512), (0, None)):
        out = subprocess.run(
            [sys.executable, "-c", STEPS, str(mib)], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout
        assert json.loads(out.splitlines()[-1]) == {"rows": ["a"], "set": want}
    from pipeline import bench, runner
    from pipeline.config import RunConfig
    from pipeline.demo import demo_config, write_demo_data

    data = tmp_path
    write_demo_data(data / "data", n=2, width=64, height=48, visibility=False)
    raw = demo_config(data / "data", data / "out")
    raw["stages"]["metric_depth"] = {"backend": "crashtest", "resources": {"num_cpus": 0.5, "concurrency": 1}}
    raw["ray"]["heap_keep_mib"] = 300
    cfg = RunConfig.model_validate(raw)
    rec = bench.record_plan(cfg, runner.plan_input(cfg, False, False))
    got = [(fn, (ctor if ctor is not None else kwargs)["heap_keep_mib"]) for fn, kwargs, ctor in rec.steps]
    assert got == [(runner._run_steps, 300), (runner._ModelStage, 300), (runner._run_steps, 300)], got
