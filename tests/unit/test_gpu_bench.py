"""scripts/gpu_bench.py on the CPU (--dry-run, tiny configs): the one GPU run it is written for must
not lose its measurements when one network fails."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "gpu_bench.py"


@pytest.fixture
def gpu_bench(monkeypatch):
    spec = importlib.util.spec_from_file_location("gpu_bench_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, mod)  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_a_failing_network_keeps_the_other_rows_and_the_json(gpu_bench, tmp_path, monkeypatch):
    real = gpu_bench.measure

    def measure(torch, arch, *args, **kwargs):
        if arch.name == "sam-vit-base":
            raise ValueError("a prompt shape this transformers rejects")
        return real(torch, arch, *args, **kwargs)

    monkeypatch.setattr(gpu_bench, "measure", measure)
    out = tmp_path / "gpu.json"
    args = ["--dry-run", "--no-backend", "--dtypes", "fp32", "--batch-sizes", "1"]
    rc = gpu_bench.main([*args, "--models", "depth-anything-v2-large,sam-vit-base", "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())["rows"]
    by_model = {r["model"]: r for r in rows}
    assert (
        by_model["depth-anything-v2-large"]["status"] == "ok"
        and by_model["depth-anything-v2-large"]["images_per_s"] > 0
    )
    assert by_model["sam-vit-base"]["status"].startswith("error: ValueError")
