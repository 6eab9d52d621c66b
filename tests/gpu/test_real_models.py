"""Real models on a GPU, when both are present (skipped otherwise: CI has neither).

Weights come from the Hugging Face cache or from folders named by environment variables, e.g.
LIFT3D_DA2_METRIC_INDOOR=/weights/Depth-Anything-V2-Metric-Indoor-Small-hf. Run with
`pytest tests/gpu -m gpu` on a machine with a GPU and the weights downloaded.
"""

import os

import numpy as np
import pytest

pytestmark = pytest.mark.gpu

torch = pytest.importorskip("torch")
if not torch.cuda.is_available():
    pytest.skip("no CUDA GPU", allow_module_level=True)

MODELS = {
    "LIFT3D_DA2_METRIC_INDOOR": "depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf",
    "LIFT3D_DEPTH_PRO": "apple/DepthPro-hf",
    "LIFT3D_SAM": "facebook/sam-vit-base",
}


def _weights(env: str) -> str:
    if os.environ.get(env):
        return os.environ[env]
    from huggingface_hub import try_to_load_from_cache

    hub_id = MODELS[env]
    if isinstance(try_to_load_from_cache(hub_id, "config.json"), str):
        return hub_id
    pytest.skip(f"weights for {hub_id} not available (download them or set {env})")


@pytest.fixture(scope="module")
def nyu(shared_data):
    from tests import rgbd_frames as rf

    return rf.load_frame(shared_data, "metric3d_kitti_nyu_demo", "rgb_00000.jpg")  # an NYU v2 frame


@pytest.mark.parametrize("env", ["LIFT3D_DA2_METRIC_INDOOR", "LIFT3D_DEPTH_PRO"])
def test_metric_depth_on_a_real_nyu_frame(env, nyu):
    from operators.backends.hf import HfDepthBackend
    from operators.geometry.metrics import depth_metrics

    stage = "metric_depth"
    be = HfDepthBackend({"backend": "hf", "model": _weights(env), "stage": stage, "options": {"device": "cuda"}})
    [out] = be.infer([nyu.rgb], [nyu.K])
    assert out["depth_metric"].shape == nyu.depth_m.shape
    m = depth_metrics(out["depth_metric"], nyu.depth_m, nyu.valid & out["valid_metric"])
    assert np.isfinite(m["abs_rel"]) and m["abs_rel"] < 0.3, m  # a sanity bound, not an accuracy claim


def test_sam_masks_on_a_real_frame(nyu):
    from operators.backends.sam import SamBackend

    be = SamBackend({"backend": "hf", "model": _weights("LIFT3D_SAM"), "options": {"device": "cuda"}})
    h, w = nyu.rgb.shape[:2]
    boxes = np.array([[w * 0.3, h * 0.3, w * 0.7, h * 0.8]])
    [masks] = be.infer_boxes([nyu.rgb], [boxes])
    assert masks.shape == (1, h, w) and 0 < masks.mean() < 0.5
