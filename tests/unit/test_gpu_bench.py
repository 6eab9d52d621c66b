"""scripts/gpu_bench.py on the CPU (--dry-run, tiny configs): the one GPU run it is written for must
not lose its measurements when one network fails."""

import importlib.util
import json
import sys
import time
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
    import torch

    # Grad mode is the caller's again (it was left off: an ONNX export of a transformer in a later test of
    # the same process then failed, aten::_transformer_encoder_layer_fwd, as soon as test order changed).
    assert torch.is_grad_enabled()
    rows = json.loads(out.read_text())["rows"]
    by_model = {r["model"]: r for r in rows}
    assert (
        by_model["depth-anything-v2-large"]["status"] == "ok"
        and by_model["depth-anything-v2-large"]["images_per_s"] > 0
    )
    assert by_model["sam-vit-base"]["status"].startswith("error: ValueError")


def test_an_fp16_oom_skips_fp32_from_that_batch_on(gpu_bench, tmp_path, monkeypatch):
    """fp32 needs twice fp16's memory: after fp16 ran out at batch 4, fp32 runs batch 1 only."""
    import torch

    real, tried = gpu_bench.measure, []

    def measure(torch_, arch, model, batch, dtype_name, *args):
        tried.append((dtype_name, batch))
        if dtype_name == "fp16" and batch >= 4:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return real(torch_, arch, model, batch, dtype_name, *args)

    monkeypatch.setattr(gpu_bench, "measure", measure)
    out = tmp_path / "gpu.json"
    args = ["--dry-run", "--no-backend", "--dtypes", "fp16,fp32", "--batch-sizes", "1,4,8", "--json", str(out)]
    assert gpu_bench.main([*args, "--models", "depth-anything-v2-large"]) == 0
    assert tried == [("fp16", 1), ("fp16", 4), ("fp32", 1)]
    status = {(r["dtype"], r["batch"]): r["status"] for r in json.loads(out.read_text())["rows"]}
    assert status[("fp16", 1)] == "ok" and status[("fp32", 1)] == "ok"
    assert status[("fp16", 4)] == "OOM" and status[("fp16", 8)] == "skipped (OOM at batch 4)"
    assert status[("fp32", 4)] == status[("fp32", 8)] == "skipped (fp16 ran out of memory at batch 4)"


def test_gpu_samples_are_placed_at_nvidia_smi_stamps(gpu_bench):
    from datetime import datetime

    sampler = gpu_bench.UtilSampler(None)  # no nvidia-smi started; parse() alone
    now_perf = time.perf_counter()
    stamp = datetime.fromtimestamp(now_perf + sampler.offset - 1.5).strftime("%Y/%m/%d %H:%M:%S.%f")[:-3]
    at, util, mem = sampler.parse(f"{stamp}, 87, 40536\n", read_at=now_perf)
    assert abs(at - (now_perf - 1.5)) < 0.002 and (util, mem) == (87.0, 40536.0)
    assert sampler.parse("not a stamp, 50, 10", read_at=now_perf)[0] == now_perf
    hours_off = datetime.fromtimestamp(now_perf + sampler.offset - 3600).strftime("%Y/%m/%d %H:%M:%S.%f")
    assert sampler.parse(f"{hours_off}, 50, 10", read_at=now_perf)[0] == now_perf  # another time zone
    assert sampler.parse("[N/A], [N/A]", read_at=now_perf) is None


def test_ooms_of_several_dtypes_are_all_remembered(gpu_bench, tmp_path, monkeypatch):
    """fp16 runs out at 8, fp32 at 4: bf16 (fp16's width) must still skip 8, not retry it."""
    import torch

    real, tried = gpu_bench.measure, []
    first_oom = {"fp16": 8, "fp32": 4, "bf16": 8}

    def measure(torch_, arch, model, batch, dtype_name, *args):
        tried.append((dtype_name, batch))
        if batch >= first_oom[dtype_name]:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory")
        return real(torch_, arch, model, batch, dtype_name, *args)

    monkeypatch.setattr(gpu_bench, "measure", measure)
    args = ["--dry-run", "--no-backend", "--dtypes", "fp16,fp32,bf16", "--batch-sizes", "1,4,8"]
    assert gpu_bench.main([*args, "--models", "depth-anything-v2-large", "--json", str(tmp_path / "g.json")]) == 0
    assert ("bf16", 8) not in tried and ("bf16", 4) in tried
