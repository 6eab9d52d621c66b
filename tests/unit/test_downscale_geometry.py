"""Depth inputs of images downscaled at decode against depth computed independently at the new size."""

import io
import json

import numpy as np
import pytest
from PIL import Image

from operators.geometry.camera import K_resize, resize_depth
from operators.stages.base import object_column
from operators.stages.decode import DecodeStage
from operators.stages.lift import LiftStage
from operators.stages.models import IntrinsicsStage, MetricDepthStage


def _floor_depth(K: np.ndarray, wh: tuple[int, int], g: np.ndarray, cam_h: float) -> np.ndarray:
    """Planar depth of a floor cam_h below the camera at every pixel centre (u, v) = (j, i); 0 above the horizon."""
    w, h = wh
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    down = g[0] * (u - K[0, 2]) / K[0, 0] + g[1] * (v - K[1, 2]) / K[1, 1] + g[2]  # ray (z = 1) · g
    with np.errstate(divide="ignore"):
        d = np.where(down > 1e-6, cam_h / down, 0.0)
    return np.where(d < 50, d, 0.0).astype(np.float32)


def _rows(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, limit: int) -> dict:
    img, dep = io.BytesIO(), io.BytesIO()
    Image.fromarray(rgb).save(img, format="PNG")
    np.save(dep, depth)
    batch = {
        "image_id": np.array(["t/0"], dtype=object),
        "error": np.array([""], dtype=object),
        "image_bytes": object_column([img.getvalue()]),
        "depth_bytes": object_column([dep.getvalue()]),
        "meta": object_column([json.dumps({"K": K.tolist()})]),
    }
    batch = DecodeStage(resize_above_pixels=limit)(batch)
    batch = IntrinsicsStage({"backend": "input", "column": "K"})(batch)
    return MetricDepthStage({"backend": "input", "column": "depth"})(batch)


@pytest.mark.parametrize("limit", [160 * 120 // 4, int(160 * 120 * 0.37)])
def test_downscaled_depth_input_is_the_surface_at_the_new_pixel_centres(limit):
    # A tilted, rolled camera over a floor, fx != fy and an off-centre principal point. After the
    # decode downscale, the depth at each new pixel must be the floor's depth along the ray K_resize
    # gives that pixel. Nearest sampling took the source pixel half a source pixel off that ray at
    # every pixel of a 2x downscale: 2-3 % depth errors and a floor 0.6 % too close to the camera.
    W, H = 160, 120
    K = np.array([[150.0, 0, 70.3], [0, 130.0, 64.8], [0, 0, 1]])
    r, p = np.radians(10.0), np.radians(30.0)  # roll, pitch down
    g = np.array([np.sin(r) * np.cos(p), np.cos(r) * np.cos(p), np.sin(p)])
    depth = _floor_depth(K, (W, H), g, 1.5)
    out = _rows(np.zeros((H, W, 3), np.uint8), depth, K, limit)
    assert out["error"][0] == ""
    d = out["depth_metric"][0]
    h, w = d.shape
    assert (w, h) != (W, H)
    K2 = np.asarray(out["K"][0])
    np.testing.assert_allclose(K2, K_resize(K, (W, H), (w, h)), atol=1e-12)
    truth = _floor_depth(K2, (w, h), g, 1.5)
    # Within 8 m: nearer the horizon neighbouring depths differ by more than resize_depth's rtol (5 %),
    # which takes them for an edge and the pixel under the centre, as before.
    inner = (truth > 0) & (truth < 8)
    assert inner.mean() > 0.5
    rel = np.abs(d[inner] / truth[inner] - 1)
    assert rel.max() < 1e-4, rel.max()

    # and the lifted floor is at the camera's true height, level
    batch = dict(out)
    batch["g_cam"] = object_column([g])
    batch["gravity_method"] = np.array(["input"], dtype=object)
    [(_, scene, err)] = list(LiftStage().scenes(batch))
    assert err == ""
    assert scene["camera"]["camera_height_m"] == pytest.approx(1.5, abs=1e-3)
    assert np.percentile(np.abs(scene["coord"][:, 2]), 90) < 1e-3


def test_resize_depth_never_mixes_two_surfaces_and_keeps_disparity_planes():
    # A depth step (2 m | 5 m) with an invalid patch: every output is one of the source's depths
    # (to float32 rounding), none in between, and both sides and the hole are still there.
    d = np.full((30, 41), 2.0, np.float32)
    d[:, 20:] = 5.0
    d[10:14, 5:9] = 0.0
    out = resize_depth(d, (20, 15))
    nearest = np.array([0.0, 2.0, 5.0])[np.abs(out[..., None] - [0.0, 2.0, 5.0]).argmin(-1)]
    np.testing.assert_allclose(out, nearest, rtol=1e-6)
    assert set(np.unique(nearest).tolist()) == {0.0, 2.0, 5.0}
    # A disparity map affine in (u, v) is interpolated in its own values: exact at the new centres.
    v, u = np.mgrid[0:30, 0:41].astype(np.float64)
    disp = (0.5 + 0.003 * u + 0.002 * v).astype(np.float32)
    got = resize_depth(disp, (17, 13), inverse=False)
    v2, u2 = np.mgrid[0:13, 0:17].astype(np.float64)
    want = 0.5 + 0.003 * ((u2 + 0.5) * 41 / 17 - 0.5) + 0.002 * ((v2 + 0.5) * 30 / 13 - 0.5)
    np.testing.assert_allclose(got, want, rtol=1e-5)
