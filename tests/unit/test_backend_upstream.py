"""Adapters for upstream model packages (MoGe, Metric3D, WildCamera, PerspectiveFields, GeoCalib).

No weights can be downloaded here, so each backend is driven by a stand-in that follows the
upstream API and conventions exactly (read from the upstream code; cited per stand-in) and
answers what a perfect model would answer for a synthetic scene with known K, depth and
gravity — in the UPSTREAM convention. The tests check that the adapters turn that into OUR
conventions (docs/conventions.md) with the exact ground truth. The stand-ins also check what they
are given (RGB vs BGR, value range, padding, sizes), as the real code would silently accept a
wrong input. A real tiny random-weight MoGe-2 runs when the `moge` package is installed.
"""

from __future__ import annotations

import math
import sys
import urllib.error
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from operators.backends import metric3d as m3d
from operators.backends.base import BackendUnavailable
from operators.backends.geocalib import GeoCalibBackend
from operators.backends.metric3d import Metric3DBackend
from operators.backends.moge import MoGeBackend, moge_version
from operators.backends.perspective_fields import PerspectiveFieldsBackend
from operators.backends.wildcamera import WildCameraBackend
from operators.geometry.gravity import angle_between_deg
from operators.geometry.synthetic import make_scene
from operators.stages.base import RowError, object_column
from operators.stages.models import RelativeDepthStage

CPU = {"device": "cpu"}


@pytest.fixture(scope="module")
def scenes():
    """Three scenes: two 160×120 (different cameras, one with an off-centre principal point) and a
    portrait 96×128, with roll/pitch of both signs."""
    return [
        make_scene(seed=1, width=160, height=120, fov_deg=60.0, roll_deg=4.0, pitch_deg=12.0, n_objects=2),
        make_scene(
            seed=2,
            width=160,
            height=120,
            fov_deg=75.0,
            roll_deg=-7.0,
            pitch_deg=-5.0,
            n_objects=2,
            principal_point=(83.25, 55.5),
        ),
        make_scene(seed=3, width=96, height=128, fov_deg=50.0, roll_deg=2.5, pitch_deg=20.0, n_objects=1),
    ]


def _match(image: np.ndarray, scenes) -> int:
    """Index of the scene whose RGB is exactly `image` (stand-ins use this to know the scene and to
    check channel order)."""
    for k, s in enumerate(scenes):
        if s.rgb.shape == image.shape and np.array_equal(s.rgb, image):
            return k
    raise AssertionError("stand-in got an image that is no scene's RGB (wrong channel order or values?)")


def _rel_err_K(K: np.ndarray, K_true: np.ndarray) -> float:
    return float(np.abs(K - K_true).max() / K_true[0, 0])


def geocalib_rp_from_up(up: np.ndarray) -> tuple[float, float]:
    """GeoCalib's `Gravity.roll` / `.pitch` (geocalib/gravity.py) of its vec3d — the up vector —
    written from its formulas, independent of our gravity module."""
    x, y, z = (float(v) for v in up)
    roll = math.asin(-x / math.sqrt(1.0 - z * z))
    if y >= 0:  # torch.where(y < 0, roll, -roll + offset), offset = -pi·sign(x)
        roll = -roll - math.pi * math.copysign(1.0, x)
    return roll, math.asin(z)


# --- MoGe -------------------------------------------------------------------------------------


class FakeMoGe:
    """moge.model.v1/v2 `MoGeModel.infer`: (B, 3, H, W) RGB in [0, 1] → depth (B, H, W) with +inf
    where masked, mask (B, H, W) bool, NORMALISED intrinsics (B, 3, 3) with cx = cy = 0.5; with
    fov_x (number or (B,) tensor) the focal follows it: fx_n = 0.5 / tan(fov_x / 2) and square
    pixels (fy_n = fx_n·W/H). v1 depth has an arbitrary scale."""

    def __init__(self, scenes, scale: float):
        self.scenes, self.scale, self.calls = scenes, scale, []

    def to(self, device):
        return self

    def eval(self):
        return self

    def infer(
        self,
        image,
        num_tokens=None,
        resolution_level=9,
        force_projection=True,
        apply_mask=True,
        fov_x=None,
        use_fp16=True,
    ):
        assert image.ndim == 4 and image.shape[1] == 3 and image.dtype == torch.float32
        assert float(image.min()) >= 0.0 and float(image.max()) <= 1.0
        b, _, h, w = image.shape
        self.calls.append({"shape": (b, h, w), "fov_x": None if fov_x is None else torch.as_tensor(fov_x).clone()})
        depth, mask, intr = [], [], []
        for j in range(b):
            rgb = np.round(image[j].permute(1, 2, 0).numpy() * 255.0).astype(np.uint8)
            s = self.scenes[_match(rgb, self.scenes)]
            if fov_x is None:
                fx_n, fy_n = s.K[0, 0] / w, s.K[1, 1] / h
            else:
                f = torch.as_tensor(fov_x).reshape(-1)
                fx_n = 0.5 / math.tan(math.radians(float(f[j] if f.numel() > 1 else f[0])) / 2.0)
                fy_n = fx_n * w / h
            intr.append([[fx_n, 0.0, 0.5], [0.0, fy_n, 0.5], [0.0, 0.0, 1.0]])
            mask.append(s.valid)
            depth.append(np.where(s.valid, s.depth_m * self.scale, np.inf) if apply_mask else s.depth_m * self.scale)
        return {
            "depth": torch.tensor(np.stack(depth), dtype=torch.float32),
            "mask": torch.tensor(np.stack(mask)),
            "intrinsics": torch.tensor(intr, dtype=torch.float32),
            "points": torch.zeros(b, h, w, 3),
        }


def test_moge_version_from_model_id():
    assert moge_version("Ruicheng/moge-vitl") == 1
    assert moge_version("Ruicheng/moge-2-vitl-normal") == 2
    assert moge_version("/models/whatever.pt", version=2) == 2
    with pytest.raises(ValueError, match="options.version"):
        moge_version("/models/whatever.pt")
    with pytest.raises(ValueError, match="scale-invariant"):
        MoGeBackend({"model": "Ruicheng/moge-vitl", "stage": "metric_depth", "options": CPU}, model=FakeMoGe([], 1))


def test_moge_v1_scale_invariant_depth_and_K(scenes):
    fake = FakeMoGe(scenes, scale=0.37)
    be = MoGeBackend({"model": "Ruicheng/moge-vitl", "stage": "relative_depth", "options": CPU}, model=fake)
    out = be.infer([s.rgb for s in scenes], [None] * 3)
    for s, r in zip(scenes, out, strict=True):
        assert r["depth_rel_kind"] == "scale_invariant_depth"
        np.testing.assert_array_equal(r["valid_rel"], s.valid)
        np.testing.assert_allclose(r["depth_rel"][s.valid], 0.37 * s.depth_m[s.valid], rtol=1e-6)
        if np.isclose(s.K[0, 2], (s.rgb.shape[1] - 1) / 2):  # MoGe's principal point is the centre
            assert _rel_err_K(r["K"], s.K) < 1e-6
    # One call per image size: the two 160×120 images together, the portrait alone.
    assert sorted(c["shape"] for c in fake.calls) == [(1, 128, 96), (2, 120, 160)]


def test_moge_v2_metric_with_known_fov_batched_per_image(scenes):
    fake = FakeMoGe(scenes, scale=1.0)
    be = MoGeBackend({"model": "Ruicheng/moge-2-vitl-normal", "stage": "metric_depth", "options": CPU}, model=fake)
    Ks = [scenes[0].K, scenes[1].K, None]
    out = be.infer([s.rgb for s in scenes], Ks)
    # The two same-size images with known K run in ONE call, each with its own horizontal FoV.
    call = next(c for c in fake.calls if c["fov_x"] is not None)
    assert call["shape"] == (2, 120, 160)
    want = [math.degrees(2 * math.atan(80.0 / s.K[0, 0])) for s in scenes[:2]]
    np.testing.assert_allclose(call["fov_x"].numpy(), want, rtol=1e-6)
    for s, r in zip(scenes, out, strict=True):
        np.testing.assert_allclose(r["depth_metric"][s.valid], s.depth_m[s.valid], rtol=1e-6)
        assert r["valid_metric"].dtype == bool and "depth_rel" not in r
    assert "K" not in out[0] and "K" not in out[1]  # a known K stays the row's K
    assert _rel_err_K(out[2]["K"], scenes[2].K) < 1e-6


def test_moge_through_relative_depth_stage(scenes, monkeypatch):
    """The stage builds the backend from its spec (real loading path patched) and maps MoGe-2's
    dict to columns; masked (+inf) pixels become invalid zeros."""
    fake = FakeMoGe(scenes, scale=1.0)
    monkeypatch.setattr(MoGeBackend, "_load", lambda self: fake)
    stage = RelativeDepthStage({"backend": "moge", "model": "Ruicheng/moge-2-vits-normal", "options": CPU})
    img = scenes[0].rgb
    batch = {"image": object_column([img]), "image_id": np.array(["a"])}
    holes = scenes[0].valid.copy()
    holes[:10] = False
    fake.scenes = [SimpleNamespace(rgb=img, K=scenes[0].K, depth_m=scenes[0].depth_m, valid=holes)]
    out = stage(batch)
    assert out["depth_rel_kind"][0] == "scale_invariant_depth"
    np.testing.assert_array_equal(out["valid_rel"][0], holes)
    assert np.all(out["depth_rel"][0][:10] == 0)
    np.testing.assert_allclose(out["depth_metric"][0][holes], scenes[0].depth_m[holes], rtol=1e-6)
    assert _rel_err_K(out["K"][0], scenes[0].K) < 1e-6


def _tiny_moge2(tmp_path):
    """A random-weight MoGe-2 (ViT-S/14) saved like a released checkpoint, in a folder whose name
    says v2."""
    from moge.model.v2 import MoGeModel

    cfg = {
        "encoder": {"backbone": "dinov2_vits14", "intermediate_layers": 4, "dim_out": 32},
        "neck": {
            "dim_in": [34, 2, 2, 2, 2],
            "dim_res_blocks": [32, 16, 16, 8, 8],
            "dim_out": [None] * 5,
            "resamplers": ["bilinear"] * 4,
            "num_res_blocks": 1,
            "res_block_hidden_norm": "layer_norm",
        },
        "points_head": {
            "dim_in": [32, 16, 16, 8, 8],
            "dim_res_blocks": [16, 16, 16, 8, 8],
            "dim_out": [None] * 4 + [3],
            "resamplers": ["bilinear"] * 4,
            "num_res_blocks": 1,
            "res_block_hidden_norm": "layer_norm",
        },
        "mask_head": {
            "dim_in": [32, 16, 16, 8, 8],
            "dim_res_blocks": [16, 16, 16, 8, 8],
            "dim_out": [None] * 4 + [1],
            "resamplers": ["bilinear"] * 4,
            "num_res_blocks": 1,
            "res_block_hidden_norm": "layer_norm",
        },
        "scale_head": {"dims": [384, 32, 1]},
        "remap_output": "exp",
    }
    torch.manual_seed(0)
    model = MoGeModel(**cfg)
    path = tmp_path / "moge-2-tiny" / "model.pt"
    path.parent.mkdir()
    torch.save({"model_config": cfg, "model": model.state_dict()}, path)
    return path


@pytest.mark.filterwarnings("ignore:In CPU autocast")  # upstream's fp32 autocast block on CPU
def test_real_moge2_loads_and_batches_like_single_calls(scenes, tmp_path):
    pytest.importorskip("moge.model.v2", reason="MoGe not installed (docs/install-models.md)")
    path = _tiny_moge2(tmp_path)
    be = MoGeBackend({"model": str(path), "stage": "metric_depth", "options": {**CPU, "num_tokens": 48}})
    imgs, Ks = [scenes[0].rgb, scenes[1].rgb], [scenes[0].K, scenes[1].K]
    batched = be.infer(imgs, Ks)
    single = [be.infer([im], [K])[0] for im, K in zip(imgs, Ks, strict=True)]
    for b, s in zip(batched, single, strict=True):
        assert b["depth_metric"].shape == (120, 160) and "K" not in b and b["valid_metric"].any()
        np.testing.assert_array_equal(b["valid_metric"], s["valid_metric"])
        np.testing.assert_allclose(b["depth_metric"], s["depth_metric"], rtol=1e-4, atol=1e-6)
    free = be.infer([scenes[2].rgb], [None])[0]
    assert free["K"].shape == (3, 3) and free["depth_metric"].shape == (128, 96)


def test_moge_weights_that_are_not_here_name_the_stage_the_model_and_what_to_do(monkeypatch):
    """Offline, MoGe's from_pretrained raised huggingface_hub's LocalEntryNotFoundError, which named
    neither the stage nor the model (QA)."""
    pytest.importorskip("moge.model.v2", reason="MoGe not installed (docs/install-models.md)")
    import huggingface_hub

    from operators.backends.base import BackendUnavailable

    # HF_HUB_OFFLINE=1, as read when huggingface_hub was imported: no retries against the network
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(BackendUnavailable) as err:
        MoGeBackend({"model": "Ruicheng/moge-2-vitl-normal", "stage": "metric_depth", "options": CPU})
    msg = str(err.value)
    assert msg.startswith("metric_depth: cannot load MoGe model 'Ruicheng/moge-2-vitl-normal'")
    assert "`hf download <id> model.pt`" in msg and "local model.pt" in msg and "\n" not in msg


# --- Metric3D ---------------------------------------------------------------------------------


class FakeMetric3D:
    """Metric3D's `model.inference({"input": x})` (mono/model/monodepth_model.py): x is the
    normalised RGB padded with the mean colour (0 after normalising) to the fixed input size; it
    returns (pred_depth, confidence, output_dict), (B, 1, H_in, W_in), depth in the CANONICAL camera
    (focal 1000 px): metric · 1000 / f_resized. Garbage in the padding, so a wrong unpad shows."""

    def __init__(self, truths, input_hw):
        self.truths, self.input_hw, self.calls = truths, input_hw, []

    def to(self, *args):
        return self

    def eval(self):
        return self

    def inference(self, data):
        x = data["input"]
        assert tuple(x.shape[2:]) == self.input_hw and len(x) == len(self.truths)
        self.calls.append(tuple(x.shape))
        mean = np.array([123.675, 116.28, 103.53], np.float32)
        std = np.array([58.395, 57.12, 57.375], np.float32)
        pred = np.full((len(x), 1, *self.input_hw), 1e4, np.float32)
        for j, (rgb, depth, K) in enumerate(self.truths):
            inp = x[j].permute(1, 2, 0).numpy()
            content = np.abs(inp).sum(-1) > 0
            rows, cols = np.flatnonzero(content.any(1)), np.flatnonzero(content.any(0))
            top, left, bh, bw = rows[0], cols[0], len(rows), len(cols)
            h, w = depth.shape
            assert abs(top - (self.input_hw[0] - bh) // 2) == 0 and abs(left - (self.input_hw[1] - bw) // 2) == 0
            # RGB order and normalisation: the content is the resized image.
            seen = inp[top : top + bh, left : left + bw] * std + mean
            want = cv2.resize(rgb.astype(np.float32), (bw, bh), interpolation=cv2.INTER_LINEAR)
            assert np.abs(seen - want).max() < 1e-2
            f_resized = 0.5 * (K[0, 0] * bw / w + K[1, 1] * bh / h)
            d = cv2.resize(depth, (bw, bh), interpolation=cv2.INTER_LINEAR)
            pred[j, 0, top : top + bh, left : left + bw] = d * 1000.0 / f_resized
        pred_t = torch.from_numpy(pred)
        conf = torch.rand(pred_t.shape)
        return pred_t, conf, {"prediction": pred_t, "confidence": conf}


def test_metric3d_decanonical_exact_on_planes(scenes):
    """Constant depth survives any resize exactly, so the metric scale must come out exact."""
    truths = [(s.rgb, np.full(s.depth_m.shape, 2.5 + k, np.float32), s.K) for k, s in enumerate(scenes)]
    fake = FakeMetric3D(truths, (616, 1064))
    be = Metric3DBackend({"model": "metric3d_vit_small", "options": CPU}, model=fake)
    out = be.infer([t[0] for t in truths], [t[2] for t in truths])
    assert fake.calls == [(3, 3, 616, 1064)]  # all sizes in one forward pass
    for k, (r, t) in enumerate(zip(out, truths, strict=True)):
        assert r["depth_metric"].shape == t[1].shape and r["valid_metric"].all()
        np.testing.assert_allclose(r["depth_metric"], 2.5 + k, rtol=2e-6)


def test_metric3d_scene_depth_convnext(scenes):
    s = scenes[1]
    fake = FakeMetric3D([(s.rgb, s.depth_m, s.K)], (544, 1216))
    be = Metric3DBackend({"model": "metric3d_convnext_large", "options": CPU}, model=fake)
    r = be.infer([s.rgb], [s.K])[0]
    # Away from depth discontinuities the up-then-down bilinear round trip is near exact.
    gy, gx = np.gradient(s.depth_m)
    smooth = cv2.erode((np.hypot(gx, gy) < 0.05 * s.depth_m).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    rel = np.abs(r["depth_metric"] - s.depth_m)[smooth] / s.depth_m[smooth]
    assert smooth.mean() > 0.8 and np.median(rel) < 1e-4 and rel.max() < 5e-3


def test_metric3d_needs_K_and_clamps(scenes):
    s = scenes[0]
    far = np.full(s.depth_m.shape, 500.0, np.float32)
    far[:, :80] = 4.0
    be = Metric3DBackend(
        {"model": "metric3d_vit_small", "options": CPU}, model=FakeMetric3D([(s.rgb, far, s.K)], (616, 1064))
    )
    with pytest.raises(RowError, match="needs K"):
        be.infer([s.rgb], [None])
    r = be.infer([s.rgb], [s.K])[0]
    assert r["depth_metric"].max() <= 300.0
    assert r["valid_metric"][:, :70].all() and not r["valid_metric"][:, 90:].any()


def test_metric3d_hub_loading_paths(monkeypatch):
    calls = []

    def fake_load(repo, entry, **kw):
        calls.append((repo, entry, kw))
        if kw.get("source") != "local":
            raise urllib.error.URLError("no network")
        return "model"

    monkeypatch.setattr(torch.hub, "load", fake_load)
    assert m3d.hub_load("yvanyin/metric3d", "metric3d_vit_small", "/clones/Metric3D", "HINT", pretrain=True) == "model"
    assert calls[-1] == ("/clones/Metric3D", "metric3d_vit_small", {"source": "local", "pretrain": True})
    with pytest.raises(BackendUnavailable, match="URLError.*HINT"):
        m3d.hub_load("yvanyin/metric3d", "metric3d_vit_small", None, "HINT", pretrain=True)


# --- WildCamera -------------------------------------------------------------------------------


class FakeWildCamera:
    """`NEWCRFIF.inference(pil_rgb, wtassumption)` (newcrfs/newcrf_incidencefield.py): resize to
    640×480, estimate K there in WildCamera's pixel coordinates (pixel centre j at u = j + 0.5),
    return diag(640/W, 480/H, 1)⁻¹ · K_640 as float32 numpy, plus the incidence field."""

    def __init__(self, scenes):
        self.scenes, self.wt = scenes, []

    def to(self, device):
        return self

    def eval(self):
        return self

    def inference(self, rgb, wtassumption=False):
        from PIL import Image

        assert isinstance(rgb, Image.Image) and rgb.mode == "RGB"
        s = self.scenes[_match(np.asarray(rgb), self.scenes)]
        self.wt.append(wtassumption)
        w, h = rgb.size
        K_wild = s.K.copy()
        K_wild[:2, 2] += 0.5
        scale = np.diag([640.0 / w, 480.0 / h, 1.0])
        K_640 = scale @ K_wild
        return (np.linalg.inv(scale) @ K_640).astype(np.float32), torch.zeros(1, 3, 480, 640)


def test_wildcamera_K_in_our_pixel_convention(scenes):
    fake = FakeWildCamera(scenes)
    be = WildCameraBackend(
        {"model": "WildCamera", "stage": "intrinsics", "options": {**CPU, "wtassumption": True}}, model=fake
    )
    out = be.infer([s.rgb for s in scenes], [None] * 3)
    assert fake.wt == [True] * 3
    for s, r in zip(scenes, out, strict=True):
        assert _rel_err_K(r["K"], s.K) < 1e-6
    assert abs(out[1]["K"][0, 2] - 83.25) < 1e-4  # the off-centre principal point, shifted back by 0.5


# --- PerspectiveFields ------------------------------------------------------------------------


class FakePerspectiveFields:
    """`PerspectiveFields.inference_batch([img_bgr, ...])` (perspective2d/perspectivefields.py,
    param_network.py): roll/pitch in DEGREES (GeoCalib's convention); centred ParamNet: pred_vfov
    in degrees and its miscomputed pred_rel_focal = 1/2/tan(vfov/90); uncentred
    ParamNetConvNextRegress: pred_rel_focal = f/H, pred_rel_cx/cy = offsets of the principal point
    from w/2, h/2 (upstream pixels: edges at 0 and w) as fractions of W and H."""

    def __init__(self, scenes, centered: bool):
        self.scenes, self.centered, self.param_on = scenes, centered, True
        self.cfg = SimpleNamespace(MODEL=SimpleNamespace(RECOVER_PP=not centered))
        self.batches = []

    def to(self, device):
        return self

    def eval(self):
        return self

    def inference_batch(self, img_bgr_list):
        self.batches.append(len(img_bgr_list))
        preds = []
        for bgr in img_bgr_list:
            s = self.scenes[_match(bgr[..., ::-1], self.scenes)]
            h, w = s.rgb.shape[:2]
            roll, pitch = geocalib_rp_from_up(-s.g_cam)
            p = {
                "pred_roll": torch.tensor(math.degrees(roll)),
                "pred_pitch": torch.tensor(math.degrees(pitch)),
            }
            if self.centered:
                vfov = math.degrees(2 * math.atan(0.5 * h / s.K[1, 1]))
                p.update(
                    pred_vfov=torch.tensor(vfov),
                    pred_rel_focal=torch.tensor(1 / 2 / math.tan(vfov / 90.0)),
                    pred_rel_cx=torch.tensor(0.0),
                    pred_rel_cy=torch.tensor(0.0),
                )
            else:
                p.update(
                    pred_rel_focal=torch.tensor(s.K[1, 1] / h, dtype=torch.float64),
                    pred_rel_cx=torch.tensor((s.K[0, 2] + 0.5 - w / 2) / w, dtype=torch.float64),
                    pred_rel_cy=torch.tensor((s.K[1, 2] + 0.5 - h / 2) / h, dtype=torch.float64),
                )
            preds.append(p)
        return preds


@pytest.mark.parametrize("centered", [True, False])
def test_perspective_fields_gravity_and_K(scenes, centered):
    use = [scenes[0], scenes[2]] if centered else scenes  # centred models assume a centred principal point
    fake = FakePerspectiveFields(use, centered)
    be = PerspectiveFieldsBackend({"model": "x", "stage": "intrinsics", "options": CPU}, model=fake)
    out = be.infer([s.rgb for s in use], [None] * len(use))
    assert fake.batches == [len(use)]  # one forward pass for all sizes
    for s, r in zip(use, out, strict=True):
        assert math.radians(angle_between_deg(r["g_cam"], s.g_cam)) < 1e-6
        assert _rel_err_K(r["K"], s.K) < 1e-6
    if centered:  # the upstream pred_rel_focal would have been far off
        s = use[0]
        assert abs(float(fake.inference_batch([s.rgb[..., ::-1]])[0]["pred_rel_focal"]) * 120 - s.K[1, 1]) > 5


def test_perspective_fields_gravity_stage_keeps_known_K(scenes):
    s = scenes[0]
    be = PerspectiveFieldsBackend(
        {"model": "x", "stage": "gravity", "options": CPU}, model=FakePerspectiveFields([s], True)
    )
    r_known, r_free = be.infer([s.rgb, s.rgb], [s.K, None])
    assert set(r_known) == {"g_cam"} and set(r_free) == {"g_cam", "K"}


def test_perspective_fields_rejects_fields_only_model(scenes):
    fake = FakePerspectiveFields(scenes, True)
    fake.param_on = False
    with pytest.raises(ValueError, match="Paramnet"):
        PerspectiveFieldsBackend({"model": "PersNet-360Cities", "options": CPU}, model=fake)


# --- GeoCalib ---------------------------------------------------------------------------------


class FakeGeoCalib:
    """`GeoCalib.calibrate(img (3, H, W) in [0, 1], camera_model, priors, shared_intrinsics)`
    (geocalib/extractor.py): batch of one without shared intrinsics; `camera.f` (1, 2) pixels,
    `camera.c` = (W/2, H/2), `gravity.rp` (1, 2) radians, `gravity.vec3d` the UP vector."""

    def __init__(self, scenes):
        self.scenes, self.priors = scenes, []

    def to(self, device):
        return self

    def eval(self):
        return self

    def calibrate(self, img, camera_model="pinhole", priors=None, shared_intrinsics=False):
        assert img.ndim == 3 and img.shape[0] == 3 and img.dtype == torch.float32 and not shared_intrinsics
        assert float(img.max()) <= 1.0
        rgb = np.round(img.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        s = self.scenes[_match(rgb, self.scenes)]
        self.priors.append({k: float(v) for k, v in (priors or {}).items()})
        h, w = rgb.shape[:2]
        roll, pitch = geocalib_rp_from_up(-s.g_cam)
        cam = SimpleNamespace(
            f=torch.tensor([[s.K[0, 0], s.K[1, 1]]]),
            c=torch.tensor([[w / 2, h / 2]]),
            size=torch.tensor([[w, h]]),
        )
        grav = SimpleNamespace(
            rp=torch.tensor([[roll, pitch]], dtype=torch.float64), vec3d=torch.tensor(-s.g_cam)[None]
        )
        return {"camera": cam, "gravity": grav}


def test_geocalib_gravity_K_and_focal_prior(scenes):
    use = [scenes[0], scenes[2]]
    fake = FakeGeoCalib(use)
    be = GeoCalibBackend({"model": "pinhole", "stage": "gravity", "options": CPU}, model=fake)
    out = be.infer([s.rgb for s in use], [use[0].K, None])
    assert fake.priors == [{"focal": pytest.approx(use[0].K[0, 0], rel=1e-6)}, {}]
    for s, r in zip(use, out, strict=True):
        assert math.radians(angle_between_deg(r["g_cam"], s.g_cam)) < 1e-6
        # vec3d is up: our g_cam must point the other way.
        assert np.dot(r["g_cam"], -s.g_cam) < -0.999
    assert "K" not in out[0] and _rel_err_K(out[1]["K"], use[1].K) < 1e-6
    intr = GeoCalibBackend({"stage": "intrinsics", "options": {**CPU, "use_known_focal": False}}, model=fake)
    r = intr.infer([use[0].rgb], [use[0].K])[0]
    assert fake.priors[-1] == {} and _rel_err_K(r["K"], use[0].K) < 1e-6


# --- missing packages -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cls, spec, hide, hint",
    [
        (MoGeBackend, {"model": "Ruicheng/moge-2-vitl-normal"}, ["moge"], "dlr-moge"),
        (PerspectiveFieldsBackend, {}, ["perspective2d"], "jinlinyi/PerspectiveFields"),
        (GeoCalibBackend, {}, ["geocalib"], "cvg/GeoCalib"),
        (Metric3DBackend, {"model": "metric3d_vit_small"}, ["mmcv"], "mmcv"),
        (WildCameraBackend, {}, ["einops"], "missing .*einops"),
    ],
)
def test_missing_package_raises_with_install_hint(monkeypatch, cls, spec, hide, hint):
    for mod in hide:
        for loaded in [k for k in sys.modules if k.startswith(mod + ".")]:
            monkeypatch.delitem(sys.modules, loaded)  # submodules imported by an earlier test
        monkeypatch.setitem(sys.modules, mod, None)  # makes `import mod` raise ImportError
    with pytest.raises(BackendUnavailable, match=hint):
        cls({**spec, "options": CPU})


@pytest.mark.parametrize(
    "stage,backend,hub",
    [("metric_depth", "metric3d", ["torchvision", "mmcv", "timm"]), ("intrinsics", "wildcamera", ["mmcv", "einops"])],
)
def test_a_torch_hub_backend_requires_what_its_hubconf_imports(stage, backend, hub):
    """`lift3d doctor` said `metric3d backend: ready` without mmcv or timm, and a run started Ray, then
    failed in the actor: the packages the repository's hubconf imports are looked up before a run too."""
    import importlib.util

    from operators.backends.base import backend_class, missing_packages

    required = [m for m, _ in backend_class(stage, backend).REQUIRES]
    assert set(hub) <= set(required)
    missing = missing_packages(stage, {"backend": backend})
    for module in hub:
        assert (importlib.util.find_spec(module) is None) == any(
            m.startswith(f"{module} is not installed") for m in missing
        )
