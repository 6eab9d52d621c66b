"""OnnxBackend on small torch models exported to ONNX in the test: outputs match the torch model
mapped back to the original pixels, one session.run per input size, K and gravity bookkeeping
against hand-computed numbers, and clear construction errors."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from operators.backends.base import BackendUnavailable, load_backend  # noqa: E402
from operators.backends.onnx import IMAGENET_MEAN, IMAGENET_STD, OnnxBackend  # noqa: E402
from operators.geometry import camera  # noqa: E402
from operators.stages.base import RowError, object_column  # noqa: E402
from operators.stages.models import build_stage  # noqa: E402

nn = torch.nn


class ConvDepthFocal(nn.Module):
    """Fully convolutional: depth (B, H, W) > 0, a validity map, and a focal head (B,)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.c1 = nn.Conv2d(3, 6, 3, padding=1)
        self.c2 = nn.Conv2d(6, 1, 3, padding=1)
        self.f = nn.Linear(6, 1)

    def forward(self, image):
        h = torch.relu(self.c1(image))
        depth = nn.functional.softplus(self.c2(h))[:, 0] + 0.5
        focal = 100.0 + 10.0 * torch.tanh(self.f(h.mean((2, 3))))[:, 0]
        return depth, image[:, 0] > 0.0, focal


class TinyViT(nn.Module):
    """ViT-like: 8 px patches, a learned position embedding (so the input size is fixed), one
    transformer layer, depth at 1/8 resolution (B, h/8, w/8)."""

    def __init__(self, h: int, w: int):
        super().__init__()
        torch.manual_seed(1)
        self.patch = nn.Conv2d(3, 16, 8, stride=8)
        self.pos = nn.Parameter(0.1 * torch.randn(1, (h // 8) * (w // 8), 16))
        self.block = nn.TransformerEncoderLayer(16, 2, 32, dropout=0.0, batch_first=True)
        self.head = nn.Linear(16, 1)
        self.grid = (h // 8, w // 8)

    def forward(self, image):
        t = self.patch(image).flatten(2).transpose(1, 2) + self.pos
        t = self.block(t)
        return nn.functional.softplus(self.head(t))[..., 0].reshape(-1, *self.grid) + 0.1


class Constant(nn.Module):
    """Outputs given constants per image (B, n) or (B,), whatever the input."""

    def __init__(self, **values):
        super().__init__()
        self.names = list(values)
        for k, v in values.items():
            self.register_buffer(k, torch.tensor(v, dtype=torch.float32))

    def forward(self, image):
        zero = image[:, :1, 0, 0] * 0.0  # (B, 1): ties the batch size to the input
        outs = [zero + getattr(self, k) for k in self.names]  # (B, n) each
        return tuple(v[:, 0] if v.shape[1] == 1 else v for v in outs)


class FocalToDepth(nn.Module):
    """Takes K (model pixels) and returns depth = fx / 1000 everywhere (a canonical-camera model)."""

    def forward(self, image, K):
        return image[:, 0] * 0.0 + (K[:, 0, 0] / 1000.0)[:, None, None]


def export(model, path, h, w, outputs, dynamic_hw=True, dynamic_batch=True, with_K=False):
    model.eval()
    args = (torch.randn(2 if dynamic_batch else 1, 3, h, w),)
    names = ["image"]
    if with_K:
        args += (torch.eye(3).repeat(args[0].shape[0], 1, 1),)
        names.append("K")
    axes = {}
    if dynamic_batch:
        axes = {"image": {0: "B"}, **{o: {0: "B"} for o in outputs}}
        if with_K:
            axes["K"] = {0: "B"}
    if dynamic_hw:
        axes["image"].update({2: "H", 3: "W"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            args,
            str(path),
            input_names=names,
            output_names=outputs,
            dynamic_axes=axes or None,
            dynamo=False,
        )
    return str(path)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    conv = ConvDepthFocal()
    vit = TinyViT(32, 48)
    return {
        "conv": (conv, export(conv, d / "conv.onnx", 40, 56, ["depth", "valid", "focal_px"])),
        "vit": (vit, export(vit, d / "vit.onnx", 32, 48, ["depth"], dynamic_hw=False)),
        "vit_b1": (
            vit,
            export(vit, d / "vit_b1.onnx", 32, 48, ["depth"], dynamic_hw=False, dynamic_batch=False),
        ),
        "focal": export(Constant(focal_px=[100.0]), d / "focal.onnx", 16, 16, ["focal_px"]),
        "fov": export(Constant(fov_deg=[90.0]), d / "fov.onnx", 16, 16, ["fov_deg"]),
        "rp": export(Constant(roll_pitch_rad=[0.1, -0.2]), d / "rp.onnx", 16, 16, ["roll_pitch_rad"]),
        "g": export(Constant(g_cam=[0.0, 2.0, 0.0]), d / "g.onnx", 16, 16, ["g_cam"]),
        "kdepth": export(FocalToDepth(), d / "kdepth.onnx", 16, 16, ["depth"], with_K=True),
    }


def images(*sizes_hw, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes_hw]


def normalise(x_uint8):
    return (x_uint8.astype(np.float32) / 255 - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)


class CountingSession:
    """Wraps an InferenceSession to count run() calls and record the batch sizes."""

    def __init__(self, session):
        self.session, self.batches = session, []

    def run(self, names, feeds):
        self.batches.append(len(next(iter(feeds.values()))))
        return self.session.run(names, feeds)


def torch_outputs(model, x_chw):
    with torch.inference_mode():
        out = model(torch.from_numpy(x_chw[None]))
    return [o[0].numpy() for o in (out if isinstance(out, tuple) else (out,))]


def test_pad_plan_by_hand_matches_torch_model(models):
    """A 100×50 image into a 64×64 input: resize to 64×32, pad 16 rows top and bottom; the
    backend's depth is the torch model's depth on that input, unpadded and resized back."""
    conv, path = models["conv"]
    be = OnnxBackend({"stage": "metric_depth", "model": path, "options": {"input_size": [64, 64]}})
    (img,) = images((50, 100))
    resized = cv2.resize(img, (64, 32), interpolation=cv2.INTER_AREA)
    x = np.zeros((64, 64, 3), np.float32)
    x[16:48] = normalise(resized)
    depth_m, valid_m, focal_m = torch_outputs(conv, np.ascontiguousarray(x.transpose(2, 0, 1)))
    want = cv2.resize(depth_m[16:48], (100, 50), interpolation=cv2.INTER_LINEAR)
    # Centre-aligned nearest (the depth's INTER_LINEAR is centre-aligned; INTER_NEAREST is not).
    want_valid = cv2.resize(valid_m[16:48].astype(np.uint8), (100, 50), interpolation=cv2.INTER_NEAREST_EXACT) > 0

    (out,) = be.infer([img], [None])
    assert out["depth_metric"].shape == (50, 100) and out["depth_metric"].dtype == np.float32
    np.testing.assert_allclose(out["depth_metric"], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out["valid_metric"], want_valid)
    assert 0 < want_valid.mean() < 1  # the valid output is not trivially all true/false
    # focal in model pixels → original: the scale is 64/100 on both axes
    np.testing.assert_allclose(out["K"][0, 0], focal_m / 0.64, rtol=1e-5)
    np.testing.assert_allclose(out["K"][:2, 2], [49.5, 24.5], atol=1e-9)


def test_fixed_input_size_one_run_for_mixed_sizes(models):
    conv, path = models["conv"]
    be = OnnxBackend({"stage": "metric_depth", "model": path, "options": {"input_size": [40, 56]}})
    be.session = CountingSession(be.session)
    ims = images((50, 100), (120, 80), (40, 56), seed=1)
    outs = be.infer(ims, [None] * 3)
    assert be.session.batches == [3]
    for im, out in zip(ims, outs, strict=True):
        assert out["depth_metric"].shape == im.shape[:2] and out["valid_metric"].shape == im.shape[:2]
        plan = camera.plan_resize_pad(im.shape[1::-1], (56, 40))
        x = normalise(plan.apply_to_image(im))
        x[_pad_mask(plan)] = 0
        depth_m = torch_outputs(conv, np.ascontiguousarray(x.transpose(2, 0, 1)))[0]
        want = cv2.resize(plan.unpad(depth_m), im.shape[1::-1], interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(out["depth_metric"], want, rtol=1e-5, atol=1e-5)


def _pad_mask(plan):
    m = np.ones(plan.model_wh[::-1], bool)
    rw, rh = plan.resized_wh
    m[plan.pad_top : plan.pad_top + rh, plan.pad_left : plan.pad_left + rw] = False
    return m


def test_dynamic_model_runs_each_size_once_at_native_resolution(models):
    conv, path = models["conv"]
    be = OnnxBackend({"stage": "metric_depth", "model": path})
    be.session = CountingSession(be.session)
    ims = images((30, 44), (25, 20), (30, 44), seed=2)
    outs = be.infer(ims, [None] * 3)
    assert sorted(be.session.batches) == [1, 2]  # one run per distinct size
    for im, out in zip(ims, outs, strict=True):
        want = torch_outputs(conv, np.ascontiguousarray(normalise(im).transpose(2, 0, 1)))[0]
        np.testing.assert_allclose(out["depth_metric"], want, rtol=1e-5, atol=1e-5)
    # multiple_of pads up: 25×20 → 32×32 model input, output still at 25×20
    be32 = OnnxBackend({"stage": "metric_depth", "model": path, "options": {"multiple_of": 16}})
    assert be32.plan(20, 25).model_wh == (32, 32)
    assert be32.infer(ims[1:2], [None])[0]["depth_metric"].shape == (25, 20)


def test_vit_fixed_size_low_res_output(models):
    """A fixed-size export is run at its size without options; its 1/8-resolution output is
    resized over the model input, unpadded, then resized to the original."""
    vit, path = models["vit"]
    be = OnnxBackend({"stage": "relative_depth", "model": path, "kind": "affine_invariant_disparity"})
    assert be.input_hw == (32, 48)
    ims = images((60, 60), (30, 90), seed=3)
    outs = be.infer(ims, [None, None])
    for im, out in zip(ims, outs, strict=True):
        plan = camera.plan_resize_pad(im.shape[1::-1], (48, 32))
        x = normalise(plan.apply_to_image(im))
        x[_pad_mask(plan)] = 0
        low = torch_outputs(vit, np.ascontiguousarray(x.transpose(2, 0, 1)))[0]
        assert low.shape == (4, 6)
        full = cv2.resize(low, (48, 32), interpolation=cv2.INTER_LINEAR)
        want = cv2.resize(plan.unpad(full), im.shape[1::-1], interpolation=cv2.INTER_LINEAR)
        assert out["depth_rel"].shape == im.shape[:2]
        np.testing.assert_allclose(out["depth_rel"], want, rtol=1e-4, atol=1e-5)
        assert out["depth_rel_kind"] == "affine_invariant_disparity" and out["valid_rel"].all()
    with pytest.raises(ValueError, match="input_size"):
        OnnxBackend({"stage": "metric_depth", "model": path, "options": {"input_size": [64, 64]}})


def test_fixed_batch_of_one_runs_per_image(models):
    vit, path = models["vit_b1"]
    ref = OnnxBackend({"stage": "metric_depth", "model": models["vit"][1]})
    be = OnnxBackend({"stage": "metric_depth", "model": path})
    be.session = CountingSession(be.session)
    ims = images((32, 48), (50, 30), (32, 48), seed=4)
    outs = be.infer(ims, [None] * 3)
    assert be.session.batches == [1, 1, 1]
    for a, b in zip(outs, ref.infer(ims, [None] * 3), strict=True):
        np.testing.assert_allclose(a["depth_metric"], b["depth_metric"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "name, options, fx, fy",
    [
        # 200×100 into 96 wide × 64 high; pad: s = min(0.48, 0.64) = 0.48 on both axes
        ("focal", {"resize": "pad"}, 100 / 0.48, 100 / 0.48),
        # stretch: sx = 96/200 = 0.48, sy = 64/100 = 0.64
        ("focal", {"resize": "stretch"}, 100 / 0.48, 100 / 0.64),
        # FoV 90° across the 96 px model width: f = 48 model px
        ("fov", {"resize": "pad"}, 48 / 0.48, 48 / 0.48),
        # across the 64 px model height: f = 32 model px
        ("fov", {"resize": "pad", "fov_axis": "y"}, 32 / 0.48, 32 / 0.48),
        ("fov", {"resize": "stretch"}, 48 / 0.48, 48 / 0.64),
    ],
)
def test_focal_outputs_map_to_original_pixels(models, name, options, fx, fy):
    be = OnnxBackend({"stage": "intrinsics", "model": models[name], "options": {"input_size": [64, 96], **options}})
    (out,) = be.infer(images((100, 200)), [None])
    K = out["K"]
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [fx, fy], rtol=1e-6)
    np.testing.assert_allclose([K[0, 2], K[1, 2]], [99.5, 49.5], atol=1e-9)
    assert K[0, 1] == 0 and K[1, 0] == 0 and K[2].tolist() == [0, 0, 1]
    assert set(out) == {"K"}


def test_gravity_outputs(models):
    be = OnnxBackend({"stage": "gravity", "model": models["rp"], "options": {"input_size": [16, 16]}})
    outs = be.infer(images((20, 30), (40, 10)), [None, None])
    r, p = 0.1, -0.2  # g_cam = −from_rp(r, p) = (sin r cos p, cos r cos p, −sin p)
    want = [math.sin(r) * math.cos(p), math.cos(r) * math.cos(p), -math.sin(p)]
    for out in outs:
        np.testing.assert_allclose(out["g_cam"], want, atol=1e-6)
    be = OnnxBackend({"stage": "gravity", "model": models["g"], "options": {"input_size": [16, 16]}})
    np.testing.assert_allclose(be.infer(images((20, 30)), [None])[0]["g_cam"], [0, 1, 0], atol=1e-7)


def test_K_input_is_fed_in_model_pixels(models):
    be = OnnxBackend({"stage": "metric_depth", "model": models["kdepth"], "options": {"input_size": [64, 96]}})
    K = camera.make_K(500.0, 500.0, 99.5, 49.5)
    (out,) = be.infer(images((100, 200)), [K])
    np.testing.assert_allclose(out["depth_metric"], 500 * 0.48 / 1000, rtol=1e-6)  # fx_model = 240
    with pytest.raises(RowError, match="takes K"):
        be.infer(images((100, 200)), [None])


def test_through_the_stage_fills_depth_and_K(models):
    _, path = models["conv"]
    stage = build_stage("metric_depth", {"backend": "onnx", "model": path, "options": {"input_size": [40, 56]}})
    ims = images((50, 100), (33, 47), seed=5)
    batch = {"image_id": np.array(["a", "b"], dtype=object), "image": object_column(ims)}
    out = stage(batch)
    assert list(out["error"]) == ["", ""]
    for i, im in enumerate(ims):
        assert out["depth_metric"][i].shape == im.shape[:2]
        assert out["K"][i].shape == (3, 3) and out["K"][i][0, 0] > 0
    assert isinstance(load_backend("gravity", {"backend": "onnx", "model": models["g"]}), OnnxBackend)


def test_external_data_and_url_loading(models, tmp_path):
    """A local file is loaded by path so weights stored beside it (the dynamo exporter's default)
    resolve; a URL is read to bytes through fsspec."""
    import fsspec
    import onnx

    _, path = models["conv"]
    ims = images((30, 40), seed=6)
    ref = OnnxBackend({"stage": "metric_depth", "model": path}).infer(ims, [None])[0]["depth_metric"]
    ext = tmp_path / "ext.onnx"
    onnx.save_model(onnx.load(path), str(ext), save_as_external_data=True, location="ext.onnx.data", size_threshold=0)
    assert (tmp_path / "ext.onnx.data").stat().st_size > 0
    for model in (str(ext), f"file://{ext}"):
        out = OnnxBackend({"stage": "metric_depth", "model": model}).infer(ims, [None])[0]["depth_metric"]
        np.testing.assert_array_equal(out, ref)
    with open(path, "rb") as f, fsspec.open("memory://lift3d-test/conv.onnx", "wb") as g:
        g.write(f.read())
    out = OnnxBackend({"stage": "metric_depth", "model": "memory://lift3d-test/conv.onnx"}).infer(ims, [None])
    np.testing.assert_array_equal(out[0]["depth_metric"], ref)
    with pytest.raises(BackendUnavailable, match="not found"):
        OnnxBackend({"stage": "metric_depth", "model": "memory://lift3d-test/missing.onnx"})


def test_emit_restricts_columns(models):
    _, path = models["conv"]
    be = OnnxBackend({"stage": "metric_depth", "model": path, "options": {"emit": ["depth_metric"]}})
    (out,) = be.infer(images((30, 40)), [None])
    assert set(out) == {"depth_metric", "valid_metric"}


def test_construction_errors(models, tmp_path):
    missing = str(tmp_path / "nope.onnx")
    with pytest.raises(BackendUnavailable, match="nope.onnx"):
        OnnxBackend({"stage": "metric_depth", "model": missing})
    with pytest.raises(BackendUnavailable, match="never downloads"):
        OnnxBackend({"stage": "metric_depth", "model": "org/some-hub-model"})
    with pytest.raises(ValueError, match=r"needs an output named 'depth'.*\['focal_px'\]"):
        OnnxBackend({"stage": "metric_depth", "model": models["focal"]})
    with pytest.raises(ValueError, match=r"'g_cam' or 'roll_pitch_rad'.*\['depth', 'valid', 'focal_px'\]"):
        OnnxBackend({"stage": "gravity", "model": models["conv"][1]})
    with pytest.raises(ValueError, match="kind"):
        OnnxBackend({"stage": "relative_depth", "model": models["conv"][1]})
    with pytest.raises(ValueError, match="resize"):
        OnnxBackend({"stage": "metric_depth", "model": models["conv"][1], "options": {"resize": "crop"}})


@pytest.mark.parametrize(
    "options, message",
    [
        ({"input_size": "abc"}, "options.input_size: must be [h, w], two whole numbers >= 1, got 'abc'"),
        ({"input_size": [518, 0]}, "options.input_size: must be [h, w], two whole numbers >= 1, got [518, 0]"),
        ({"resize": "crop"}, "options.resize: must be one of 'pad', 'stretch', got 'crop'"),
        ({"mean": [0, 0]}, "options.mean: must be three numbers (R, G, B), got [0, 0]"),
        ({"std": [1, 0, 1]}, "options.std: must be three positive numbers"),
        ({"depth": "disparity"}, "options.depth: must be one of 'metric', 'relative', 'ignore'"),
        ({"multiple_of": 2.5}, "options.multiple_of: must be a whole number >= 1"),
        ({"max_side": -1}, "options.max_side: must be in (0, inf), got -1"),
        ({"fov_axis": "z"}, "options.fov_axis: must be one of 'x', 'y'"),
    ],
)
def test_option_values_are_refused_at_config_load(options, message, tmp_path):
    """Each was a ValueError (or int('a')) in the actor's __init__, met only once Ray had started the run;
    `lift3d validate` passed them (QA)."""
    from pipeline.config import ConfigError, load_config
    from pipeline.demo import demo_config

    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")  # config load reads no model: the path need only exist
    raw = demo_config(tmp_path, str(tmp_path / "out"))
    raw["stages"]["metric_depth"] = {"backend": "onnx", "model": str(model), "options": options}
    with pytest.raises(ConfigError) as e:
        load_config(raw)
    assert f"stages.metric_depth.{message}" in str(e.value)
    ok = {"input_size": [518.0, 518], "mean": [0, 0, 0], "std": [1, 1, 1], "multiple_of": 14, "max_side": 1024.5}
    raw["stages"]["metric_depth"]["options"] = ok
    assert load_config(raw).stages.metric_depth.options == ok
