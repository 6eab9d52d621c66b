"""SamBackend on tiny random SAM / SAM 2 models saved with save_pretrained and loaded back with
from_pretrained(path): shapes for 0, 1 and 5 boxes, batched == box by box, the box coordinates
the prompt encoder receives against hand computation, and post-processing equal to
transformers' own SamImageProcessor.post_process_masks."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from operators.backends.base import BackendUnavailable, load_backend  # noqa: E402
from operators.backends.sam import SamBackend  # noqa: E402
from operators.stages.base import RowError  # noqa: E402

SAM_SIZE, SAM2_SIZE = 256, 128


def tiny_sam(path):
    from tests.tiny_models import build_sam

    return str(build_sam(path))  # a SAM_SIZE (256) input, like the real processor's 1024


def tiny_sam2(path):
    from transformers import (
        Sam2Config,
        Sam2HieraDetConfig,
        Sam2MaskDecoderConfig,
        Sam2Model,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
    )

    torch.manual_seed(0)
    backbone = Sam2HieraDetConfig(hidden_size=12, image_size=SAM2_SIZE, embed_dim_per_stage=[12, 24, 48, 96])
    config = Sam2Config(
        vision_config=Sam2VisionConfig(
            backbone_config=backbone,
            backbone_channel_list=[96, 48, 24, 12],
            backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]],
            fpn_hidden_size=32,
        ),
        prompt_encoder_config=Sam2PromptEncoderConfig(
            hidden_size=32, image_size=SAM2_SIZE, patch_size=16, mask_input_channels=8
        ),
        mask_decoder_config=Sam2MaskDecoderConfig(
            hidden_size=32, mlp_dim=64, num_hidden_layers=2, num_attention_heads=4, iou_head_hidden_dim=32
        ),
    )
    Sam2Model(config).eval().save_pretrained(path)
    # What Sam2ImageProcessor writes (it cannot be built here: it needs torchvision).
    (path / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "image_processor_type": "Sam2ImageProcessor",
                "size": {"height": SAM2_SIZE, "width": SAM2_SIZE},
                "do_normalize": True,
                "image_mean": [0.485, 0.456, 0.406],
                "image_std": [0.229, 0.224, 0.225],
            }
        )
    )
    return str(path)


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    root = tmp_path_factory.mktemp("sam")
    (root / "sam").mkdir()
    (root / "sam2").mkdir()
    return {"sam": tiny_sam(root / "sam"), "sam2": tiny_sam2(root / "sam2")}


@pytest.fixture(scope="module")
def backends(paths):
    return {k: SamBackend({"model": p, "options": {"device": "cpu"}}) for k, p in paths.items()}


def images(*sizes_hw, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes_hw]


def random_boxes(n, h, w, seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform([-0.5, -0.5], [w * 0.6, h * 0.6], (n, 2))
    b = a + rng.uniform(4, [w * 0.4, h * 0.4], (n, 2))
    return np.concatenate([a, b], axis=1)


def capture_boxes(backend):
    """Record the input_boxes each prompt-encoder call receives."""
    seen = []

    def hook(module, args, kwargs):
        seen.append(kwargs["input_boxes"].detach().cpu().numpy().copy())

    handle = backend.model.prompt_encoder.register_forward_pre_hook(hook, with_kwargs=True)
    return seen, handle


@pytest.mark.parametrize("family", ["sam", "sam2"])
def test_shapes_and_dtypes_for_0_1_5_boxes(backends, family):
    be = backends[family]
    assert be.family == family
    ims = images((200, 300), (120, 90), (64, 64), seed=1)
    boxes = [np.zeros((0, 4)), random_boxes(1, 120, 90, 2), random_boxes(5, 64, 64, 3)]
    seen, handle = capture_boxes(be)
    try:
        out = be.infer_boxes(ims, boxes)
    finally:
        handle.remove()
    assert [m.shape for m in out] == [(0, 200, 300), (1, 120, 90), (5, 64, 64)]
    assert all(m.dtype == bool for m in out)
    assert [s.shape for s in seen] == [(1, 1, 4), (1, 5, 4)]  # one decoder call per image with boxes
    assert 0 < out[2].mean() < 1  # random weights still give non-trivial masks


@pytest.mark.parametrize("family", ["sam", "sam2"])
def test_batched_equals_box_by_box(paths, backends, family):
    batched = backends[family]
    one_by_one = SamBackend({"model": paths[family], "options": {"device": "cpu", "max_boxes_per_call": 1}})
    ims = images((150, 100), (80, 160), seed=4)
    boxes = [random_boxes(5, 150, 100, 5), random_boxes(3, 80, 160, 6)]
    seen, handle = capture_boxes(one_by_one)
    try:
        ref = [one_by_one._run([im], [b], binarize=False)[0] for im, b in zip(ims, boxes, strict=True)]
    finally:
        handle.remove()
    assert len(seen) == 8 and all(s.shape == (1, 1, 4) for s in seen)
    logits = batched._run(ims, boxes, binarize=False)  # both images embedded in one encoder call
    masks = batched.infer_boxes(ims, boxes)
    for lg, r, m in zip(logits, ref, masks, strict=True):
        np.testing.assert_allclose(lg, r, atol=2e-4, rtol=1e-4)
        sure = np.abs(r) > 1e-3
        np.testing.assert_array_equal(m[sure], r[sure] > 0)


def test_sam_box_coordinates_and_padding_by_hand(backends):
    """300×200 image, L = 256: the processor resizes to 256×171 (int(200·256/300 + 0.5)) and pads
    the bottom; a box edge u maps to (u + 0.5)·256/300 − 0.5, v to (v + 0.5)·171/200 − 0.5."""
    be = backends["sam"]
    (im,) = images((200, 300), seed=7)
    box = np.array([[10.5, 20.25, 100.0, 150.0], [-0.5, -0.5, 299.5, 199.5]])
    seen, handle = capture_boxes(be)
    pix = []
    h2 = be.model.vision_encoder.register_forward_pre_hook(lambda m, a: pix.append(a[0].detach().clone()))
    try:
        be.infer_boxes([im], [box])
    finally:
        handle.remove()
        h2.remove()
    sx, sy = 256 / 300, 171 / 200
    want = [
        [(10.5 + 0.5) * sx - 0.5, (20.25 + 0.5) * sy - 0.5, (100 + 0.5) * sx - 0.5, (150 + 0.5) * sy - 0.5],
        [-0.5, -0.5, 255.5, 170.5],  # the image's edges land on the resized content's edges
    ]
    np.testing.assert_allclose(seen[0][0], want, atol=1e-4)
    (x,) = pix
    assert x.shape == (1, 3, 256, 256)
    assert torch.all(x[0, :, 171:] == 0) and torch.all(x[0, :, :171].abs().sum(0) > 0)


def test_sam2_box_coordinates_by_hand(backends):
    """SAM 2 stretches to L×L = 128×128: u' = (u + 0.5)·128/300 − 0.5, v' = (v + 0.5)·128/200 − 0.5."""
    be = backends["sam2"]
    (im,) = images((200, 300), seed=8)
    box = np.array([[10.5, 20.25, 100.0, 150.0], [-0.5, -0.5, 299.5, 199.5]])
    seen, handle = capture_boxes(be)
    try:
        be.infer_boxes([im], [box])
    finally:
        handle.remove()
    sx, sy = 128 / 300, 128 / 200
    want = [
        [(10.5 + 0.5) * sx - 0.5, (20.25 + 0.5) * sy - 0.5, (100 + 0.5) * sx - 0.5, (150 + 0.5) * sy - 0.5],
        [-0.5, -0.5, 127.5, 127.5],
    ]
    np.testing.assert_allclose(seen[0][0], want, atol=1e-4)


def test_sam_post_processing_matches_transformers(backends):
    """Our un-pad + resize of the low-resolution logits equals SamImageProcessor.post_process_masks."""
    be = backends["sam"]
    ims = images((200, 300), (333, 111), seed=9)
    boxes = [random_boxes(4, 200, 300, 10), random_boxes(2, 333, 111, 11)]
    low = []
    handle = be.model.register_forward_hook(lambda m, a, out: low.append(out.pred_masks.detach().clone()))
    try:
        masks = be.infer_boxes(ims, boxes)
    finally:
        handle.remove()
    feats = be.processor(images=ims, input_data_format="channels_last", return_tensors="pt")
    for lm, m, osize, rsize in zip(low, masks, feats["original_sizes"], feats["reshaped_input_sizes"], strict=True):
        assert lm.shape[:3] == (1, len(m), 1)
        ref = be.processor.post_process_masks([lm[0]], [osize.tolist()], [rsize.tolist()])[0]  # (M, 1, H, W)
        np.testing.assert_array_equal(m, ref[:, 0].numpy())


def test_boxes_outside_the_image_are_clipped(backends):
    be = backends["sam"]
    (im,) = images((100, 100), seed=12)
    seen, handle = capture_boxes(be)
    try:
        be.infer_boxes([im], [np.array([[-20.0, -3.0, 500.0, 50.0]])])
    finally:
        handle.remove()
    np.testing.assert_allclose(seen[0][0, 0], [-0.5, -0.5, 255.5, (50 + 0.5) * 2.56 - 0.5], atol=1e-4)


def test_errors(paths, backends, tmp_path):
    be = backends["sam"]
    (im,) = images((50, 60))
    with pytest.raises(RowError, match=r"\(M, 4\)"):
        be.infer_boxes([im], [np.zeros((2, 3))])
    with pytest.raises(RowError, match="non-finite"):
        be.infer_boxes([im], [np.array([[0, 0, np.nan, 4]])])
    with pytest.raises(RowError, match="x1 >= x0"):
        be.infer_boxes([im], [np.array([[10, 0, 5, 4]])])
    with pytest.raises(ValueError, match="2 box arrays"):
        be.infer_boxes([im], [np.zeros((0, 4))] * 2)
    with pytest.raises(BackendUnavailable, match="not found"):
        SamBackend({"model": str(tmp_path / "missing"), "options": {"device": "cpu"}})
    other = tmp_path / "bert"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(ValueError, match="'bert' model"):
        SamBackend({"model": str(other)})
    wrong = tmp_path / "wrong_size"
    shutil.copytree(paths["sam"], wrong)
    cfg = json.loads((wrong / "preprocessor_config.json").read_text())
    cfg["size"] = {"longest_edge": 1024}
    (wrong / "preprocessor_config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="256x256 input"):
        SamBackend({"model": str(wrong), "options": {"device": "cpu"}})
    assert isinstance(load_backend("box_masks", {"backend": "hf", "model": paths["sam"]}), SamBackend)
