"""The transformers depth backends on tiny random-weight checkpoints saved to disk and loaded back
through the real `from_pretrained(folder)` path. The numbers mean nothing; what is checked is the
plumbing: preprocessing equal to transformers' own image processors (or, for Depth Pro, whose
processor needs torchvision, to an independent re-derivation of it), outputs mapped back to each
original H×W, depth kinds, Depth Pro's K and focal rescaling, batching invariance, and the stages
end to end."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from operators.backends.base import BackendUnavailable  # noqa: E402
from operators.backends.hf import HfDepthBackend, keep_aspect_size  # noqa: E402
from operators.geometry.camera import make_K  # noqa: E402
from operators.stages.models import IntrinsicsStage, MetricDepthStage, RelativeDepthStage  # noqa: E402
from tests import tiny_models as tm  # noqa: E402

SIZES_HW = [(75, 100), (64, 64), (81, 37)]  # (H, W): landscape, square, portrait


def _image(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth gradient plus noise, so resampling differences would show."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([255 * xx / w, 255 * yy / h, 128 + 60 * np.sin(xx / 5.0)], axis=-1)
    return np.clip(base + rng.normal(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)


IMAGES = [_image(h, w, i) for i, (h, w) in enumerate(SIZES_HW)]


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("hf_models")
    return {
        "da_rel": tm.build_depth_anything(root / "da_rel"),
        "da_metric": tm.build_depth_anything(root / "da_metric", metric=True, max_depth=20, seed=1),
        "depth_pro": tm.build_depth_pro(root / "depth_pro"),
        "zoe": tm.build_zoedepth(root / "zoe"),
    }


def _backend(path, stage: str, **options) -> HfDepthBackend:
    return HfDepthBackend({"backend": "hf", "model": str(path), "stage": stage, "batch_size": 4, "options": options})


@functools.lru_cache(maxsize=8)
def _raw_model(path: str):
    return transformers.AutoModelForDepthEstimation.from_pretrained(str(path)).eval()


def _assert_close_but_a_rare_pixel(actual, desired, rtol: float, atol: float = 0.0) -> None:
    """All values within 10 × (rtol, atol) and all but 0.1 % within (rtol, atol). A random-weight network
    amplifies float32 rounding at the odd pixel, and that rounding depends on the kernels torch picks for
    a shape on a CPU: on an AMD EPYC one pixel in 7 447 differed by 1.5e-4 (the median 2e-7) where a
    Xeon's stayed within 1e-4. A wrong resize, crop or batch mix-up moves most pixels, not one."""
    a, d = np.asarray(actual, np.float64), np.asarray(desired, np.float64)
    np.testing.assert_allclose(a, d, rtol=10 * rtol, atol=10 * atol)
    beyond = np.abs(a - d) > atol + rtol * np.abs(d)
    assert beyond.mean() <= 1e-3, f"{beyond.sum()} of {beyond.size} values beyond rtol={rtol}, atol={atol}"


def _bilinear(m: torch.Tensor, hw) -> np.ndarray:
    return torch.nn.functional.interpolate(m[None, None], size=hw, mode="bilinear", align_corners=False)[0, 0].numpy()


# --- resize rules --------------------------------------------------------------------------


@pytest.mark.parametrize("hw", [(480, 640), (1000, 300), (75, 100), (81, 37), (518, 518), (2000, 3000)])
def test_keep_aspect_size_matches_transformers(hw):
    from transformers.models.dpt.image_processing_pil_dpt import get_resize_output_image_size as dpt_size
    from transformers.models.zoedepth.image_processing_pil_zoedepth import (
        get_resize_output_image_size as zoe_size,
    )

    h, w = hw
    img = np.zeros((3, h, w), np.float32)
    ref = dpt_size(img, (518, 518), keep_aspect_ratio=True, multiple=14)
    assert keep_aspect_size(h, w, (518, 518), 14) == (ref.height, ref.width)
    assert keep_aspect_size(h, w, (384, 512), 32) == tuple(int(v) for v in zoe_size(img, (384, 512), True, 32))


def test_large_image_gets_shorter_side_518():
    h, w = keep_aspect_size(1080, 1920, (518, 518), 14)
    assert h == 518 and w % 14 == 0 and abs(w / h - 1920 / 1080) < 0.03


# --- Depth Anything ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["da_rel", "da_metric"])
def test_depth_anything_matches_processor_and_model(models, name):
    """Each image's output is the model run on exactly the DPT image processor's pixel values,
    bilinearly upsampled to the original size; kinds and dtypes are right."""
    path = models[name]
    stage = "metric_depth" if name == "da_metric" else "relative_depth"
    res = _backend(path, stage).infer(IMAGES, [None] * len(IMAGES))
    processor = transformers.AutoImageProcessor.from_pretrained(str(path))
    model = _raw_model(str(path))
    for img, r in zip(IMAGES, res, strict=True):
        px = processor(images=img, return_tensors="pt")["pixel_values"]
        assert px.shape[-1] % 14 == 0 and px.shape[-2] % 14 == 0
        with torch.inference_mode():
            expected = _bilinear(model(pixel_values=px).predicted_depth[0], img.shape[:2])
        col = "depth_metric" if name == "da_metric" else "depth_rel"
        d = r[col]
        assert d.shape == img.shape[:2] and d.dtype == np.float32
        assert r[col.replace("depth", "valid")].dtype == bool
        np.testing.assert_allclose(d, expected, rtol=1e-4, atol=1e-4 * float(np.abs(expected).max()))
        assert np.ptp(d) > 0  # the tiny model's output does vary across the image
        if name == "da_rel":
            assert r["depth_rel_kind"] == "affine_invariant_disparity" and "depth_metric" not in r
        else:
            assert "depth_rel" not in r and d.min() >= 0 and d.max() <= 20 + 1e-4


def test_depth_anything_input_size_option(models):
    b = _backend(models["da_rel"], "relative_depth", input_size=140)
    x = b._prepare(IMAGES[0])  # 75×100 upscaled: the longer side to 140, 75·1.4 = 105 rounds (half-even) to 8·14
    assert tuple(x.shape) == (3, 112, 140)
    assert b.infer(IMAGES[:1], [None])[0]["depth_rel"].shape == (75, 100)


def test_stage_and_model_kind_mismatches(models):
    with pytest.raises(ValueError, match="relative Depth Anything"):
        _backend(models["da_rel"], "metric_depth")
    with pytest.raises(ValueError, match="predicts no camera"):
        _backend(models["da_metric"], "intrinsics")
    # A metric model serving the relative stage: its metres are exact up to one scale.
    r = _backend(models["da_metric"], "relative_depth").infer(IMAGES[:1], [None])[0]
    assert r["depth_rel_kind"] == "scale_invariant_depth" and r["depth_rel"].shape == (75, 100)


def test_dtype_options(models):
    with pytest.raises(ValueError, match="float16 needs CUDA"):
        _backend(models["da_metric"], "metric_depth", device="cpu", dtype="float16")
    with pytest.raises(ValueError, match="dtype must be one of"):
        _backend(models["da_metric"], "metric_depth", dtype="int8")
    r = _backend(models["da_metric"], "metric_depth", device="cpu", dtype="bfloat16").infer(IMAGES[:1], [None])[0]
    assert r["depth_metric"].dtype == np.float32 and r["depth_metric"].shape == (75, 100)


# --- Depth Pro -----------------------------------------------------------------------------


def _depth_pro_reference(path, img: np.ndarray):
    """Depth Pro's contract re-derived from transformers' DepthProImageProcessor: rescale to
    [0, 1], normalise with mean = std = 0.5, resize (bilinear, no antialias) to 128×128; then
    f = 0.5·W / tan(fov/2) and depth = 1 / clamp(upsample(inv · W / f), 1e-4, 1e4)."""
    x = torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255.0
    x = torch.nn.functional.interpolate((x - 0.5) / 0.5, size=(128, 128), mode="bilinear", align_corners=False)
    with torch.inference_mode():
        out = _raw_model(str(path))(pixel_values=x)
    fov = float(out.field_of_view.reshape(-1)[0])
    h, w = img.shape[:2]
    f = 0.5 * w / math.tan(math.radians(fov) / 2)
    inv = torch.from_numpy(_bilinear(out.predicted_depth[0] * (w / f), (h, w)))
    return fov, f, (1.0 / inv.clamp(1e-4, 1e4)).numpy(), ((inv > 1e-4) & (inv < 1e4)).numpy()


def test_depth_pro_intrinsics_K_and_depth(models):
    path = models["depth_pro"]
    res = _backend(path, "intrinsics").infer(IMAGES, [None] * len(IMAGES))
    for img, r in zip(IMAGES, res, strict=True):
        h, w = img.shape[:2]
        fov, f, depth, valid = _depth_pro_reference(path, img)
        assert 0 < fov < 180 and r["fov_deg"] == pytest.approx(fov, rel=1e-5)
        np.testing.assert_allclose(r["K"], make_K(f, f, (w - 1) / 2, (h - 1) / 2), rtol=1e-5)
        assert r["depth_metric"].shape == (h, w) and r["depth_metric"].dtype == np.float32
        np.testing.assert_array_equal(r["valid_metric"], valid)
        assert valid.any()
        _assert_close_but_a_rare_pixel(r["depth_metric"][valid], depth[valid], rtol=1e-4)
        assert r["focal_source"] == "fov"


def test_depth_pro_known_K_rescales_depth(models):
    path = models["depth_pro"]
    img = IMAGES[0]
    h, w = img.shape[:2]
    _, f_pred, depth_pred, valid = _depth_pro_reference(path, img)
    K_known = make_K(2.0 * f_pred, 2.0 * f_pred, w / 2, h / 2)
    r = _backend(path, "metric_depth").infer([img], [K_known])[0]
    assert "K" not in r  # never overwrite the intrinsics stage's K
    assert r["focal_source"] == "K" and r["focal_px"] == pytest.approx(2.0 * f_pred)
    both = valid & r["valid_metric"]
    assert both.mean() > 0.5
    np.testing.assert_allclose(r["depth_metric"][both], 2.0 * depth_pred[both], rtol=1e-4)
    # Without a K the metric stage reports the predicted one; the intrinsics stage ignores a given K.
    r_none = _backend(path, "metric_depth").infer([img], [None])[0]
    assert r_none["K"][0, 0] == pytest.approx(f_pred, rel=1e-5)
    r_int = _backend(path, "intrinsics").infer([img], [K_known])[0]
    assert r_int["K"][0, 0] == pytest.approx(f_pred, rel=1e-5) and r_int["focal_source"] == "fov"


# --- ZoeDepth ------------------------------------------------------------------------------


def test_zoedepth_matches_processor_and_removes_padding(models):
    """Our input equals ZoeDepthImageProcessorPil's (reflect pad, keep-aspect resize, normalise);
    the output is upsampled to the padded size and the padding cropped off, as its
    post-processing does (bilinear here instead of its bicubic)."""
    path = models["zoe"]
    res = _backend(path, "metric_depth").infer(IMAGES, [None] * len(IMAGES))
    processor = transformers.AutoImageProcessor.from_pretrained(str(path))
    model = _raw_model(str(path))
    b = _backend(path, "metric_depth")
    for img, r in zip(IMAGES, res, strict=True):
        h, w = img.shape[:2]
        px = processor(images=img, return_tensors="pt")["pixel_values"]
        np.testing.assert_allclose(b._prepare(img).numpy(), px[0].numpy(), atol=1e-5)
        with torch.inference_mode():
            pred = model(pixel_values=px).predicted_depth[0]
        ph, pw = int(math.sqrt(h / 2) * 3), int(math.sqrt(w / 2) * 3)
        expected = _bilinear(pred, (h + 2 * ph, w + 2 * pw))[ph : ph + h, pw : pw + w]
        assert r["depth_metric"].shape == (h, w) and r["depth_metric"].dtype == np.float32
        np.testing.assert_allclose(r["depth_metric"], expected, rtol=1e-4)
        assert r["valid_metric"].all() and np.ptp(r["depth_metric"]) > 0


# --- batching ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "stage", "col"),
    [
        ("da_rel", "relative_depth", "depth_rel"),
        ("da_metric", "metric_depth", "depth_metric"),
        ("depth_pro", "metric_depth", "depth_metric"),
        ("zoe", "metric_depth", "depth_metric"),
    ],
)
def test_batching_does_not_change_outputs(models, name, stage, col):
    b = _backend(models[name], stage)
    same = [IMAGES[0], _image(*SIZES_HW[0], seed=7)]  # two same-size images: one forward pass
    mixed = [IMAGES[0], IMAGES[1], same[1], IMAGES[2]]  # three sizes interleaved
    together = b.infer(mixed, [None] * 4)
    alone = [b.infer([img], [None])[0] for img in mixed]
    for t, a in zip(together, alone, strict=True):
        _assert_close_but_a_rare_pixel(t[col], a[col], rtol=1e-4, atol=1e-5 * float(np.abs(a[col]).max()))
    assert not np.allclose(together[0][col], together[2][col])  # different images, different maps


# --- stages end to end ---------------------------------------------------------------------


def _batch(images) -> dict:
    col = np.empty(len(images), dtype=object)
    for i, img in enumerate(images):
        col[i] = img
    return {
        "image_id": np.array([f"img{i}" for i in range(len(images))], dtype=object),
        "image": col,
        "error": np.array([""] * len(images), dtype=object),
    }


def test_stages_end_to_end(models):
    spec = {"backend": "hf", "batch_size": 4, "options": {}}
    rel = RelativeDepthStage(dict(spec, model=str(models["da_rel"])))(_batch(IMAGES))
    assert list(rel["depth_rel_kind"]) == ["affine_invariant_disparity"] * 3 and not any(rel["error"])
    assert [d.shape for d in rel["depth_rel"]] == SIZES_HW

    zoe = MetricDepthStage(dict(spec, model=str(models["zoe"])))(_batch(IMAGES))
    assert [d.shape for d in zoe["depth_metric"]] == SIZES_HW and not any(zoe["error"])
    assert all(v.all() for v in zoe["valid_metric"])

    # Depth Pro as the intrinsics stage fills K and depth_metric; metric_depth `provided` uses them.
    batch = IntrinsicsStage(dict(spec, model=str(models["depth_pro"])))(_batch(IMAGES))
    assert not any(batch["error"])
    for K, (h, w) in zip(batch["K"], SIZES_HW, strict=True):
        assert K.shape == (3, 3) and K[0, 0] == K[1, 1] > 0 and (K[0, 2], K[1, 2]) == ((w - 1) / 2, (h - 1) / 2)
    assert all(m.startswith("hf:") for m in batch["K_method"])
    batch = MetricDepthStage({"backend": "provided"})(batch)
    assert [d.shape for d in batch["depth_metric"]] == SIZES_HW
    assert all(
        d.dtype == np.float32 and (d[v] > 0).all()
        for d, v in zip(batch["depth_metric"], batch["valid_metric"], strict=True)
    )

    # A metric stage after the intrinsics stage rescales by that K and keeps it.
    K_before = [K.copy() for K in batch["K"]]
    batch = MetricDepthStage(dict(spec, model=str(models["depth_pro"])))(batch)
    assert all(np.array_equal(a, b) for a, b in zip(batch["K"], K_before, strict=True))


def test_bad_image_fails_only_its_row(models):
    images = [IMAGES[0], np.zeros((10, 10), np.uint8), IMAGES[1]]
    out = MetricDepthStage({"backend": "hf", "model": str(models["da_metric"]), "batch_size": 4})(_batch(images))
    assert out["error"][0] == "" and out["error"][2] == "" and "uint8 RGB" in out["error"][1]
    assert out["depth_metric"][2].shape == SIZES_HW[1]


# --- construction errors -------------------------------------------------------------------


def test_missing_model_path_is_a_clear_error(tmp_path):
    missing = tmp_path / "no_such_model"
    with pytest.raises(BackendUnavailable, match="no_such_model"):
        _backend(missing, "metric_depth")
    with pytest.raises(EnvironmentError, match=str(missing)):
        MetricDepthStage({"backend": "hf", "model": str(missing)})


def test_unsupported_model_type(tmp_path):
    path = tm.build_sam(tmp_path / "sam")
    assert transformers.SamModel.from_pretrained(str(path)) is not None  # the SAM builder round-trips
    with pytest.raises(ValueError, match="'sam'.*supported"):
        _backend(path, "metric_depth")


@pytest.mark.parametrize(
    "stage, options, message",
    [
        ("metric_depth", {"dtype": "float8"}, "options.dtype: must be one of 'float32', 'float16', 'bfloat16'"),
        ("metric_depth", {"input_size": "abc"}, "options.input_size: must be a whole number >= 1, got 'abc'"),
        ("metric_depth", {"input_size": 0}, "options.input_size: must be a whole number >= 1, got 0"),
        ("box_masks", {"max_boxes_per_call": 0}, "options.max_boxes_per_call: must be a whole number >= 1"),
        ("box_masks", {"mask_threshold": "high"}, "options.mask_threshold: must be a number, got 'high'"),
    ],
)
def test_option_values_are_refused_at_config_load(stage, options, message, tmp_path):
    """`dtype: float8` and `input_size: abc` failed in the actor (int('abc')), after Ray started; an
    input_size of 0 fell back to the processor's size without a word (QA). Now refused at load."""
    from pipeline.config import ConfigError, load_config
    from pipeline.demo import demo_config

    raw = demo_config(tmp_path, str(tmp_path / "out"))
    raw["stages"][stage] = {"backend": "hf", "model": "org/some-model", "options": options}
    with pytest.raises(ConfigError) as e:
        load_config(raw)
    assert f"stages.{stage}.{message}" in str(e.value)
