"""Several model stages in one actor (`actor_group`)."""

import json

import numpy as np
import pytest

from pipeline.config import ConfigError, load_config
from pipeline.runner import _ModelStage, _stage_groups
from tests.tiny_models import build_depth_anything, build_depth_pro


def _cfg(tmp_path, **over):
    for d in ("dp", "da"):  # the model folders must exist for the config to load
        (tmp_path / d).mkdir(exist_ok=True)
    raw = {
        "source": {"type": "folder", "path": str(tmp_path)},
        "stages": {
            "intrinsics": {"backend": "hf", "model": str(tmp_path / "dp"), "actor_group": "gpu0"},
            "relative_depth": {"backend": "hf", "model": str(tmp_path / "da"), "actor_group": "gpu0",
                               "kind": "affine_invariant_disparity"},
            "metric_depth": {"backend": "provided"},
            "gravity": {"backend": "floor_plane"},
        },
        "fusion": {"method": "disparity_scale_shift"},
        "output": str(tmp_path / "out"),
    }  # fmt: skip
    for k, v in over.items():
        raw["stages"][k] = v
    return load_config(raw)


def test_groups_are_consecutive_model_stages(tmp_path):
    assert _stage_groups(_cfg(tmp_path)) == [["intrinsics", "relative_depth"], ["metric_depth"], ["gravity"]]
    with pytest.raises(ConfigError, match="only model backends"):
        _cfg(tmp_path, gravity={"backend": "floor_plane", "actor_group": "gpu0"})
    bad = {"backend": "geocalib", "actor_group": "gpu0"}
    with pytest.raises(ConfigError, match="must be consecutive"):
        _cfg(tmp_path, metric_depth={"backend": "input", "column": "d"}, gravity=bad)


def test_one_actor_runs_both_models_on_a_batch(tmp_path):
    build_depth_pro(tmp_path / "dp")
    build_depth_anything(tmp_path / "da")
    cfg = _cfg(tmp_path)
    names = _stage_groups(cfg)[0]
    specs = [getattr(cfg.stages, n).model_dump(mode="json") for n in names]
    actor = _ModelStage(names, specs, str(tmp_path / "out"), {}, max_crashes=2)
    imgs = [np.random.default_rng(i).integers(0, 255, (40 + 8 * i, 56, 3), dtype=np.uint8) for i in range(2)]
    batch = {"image_id": np.array(["a", "b"], dtype=object), "error": np.array(["", ""], dtype=object)}
    batch["image"] = np.empty(2, dtype=object)
    batch["image"][0], batch["image"][1] = imgs
    out = actor(batch)
    for i, img in enumerate(imgs):
        assert out["error"][i] == ""
        assert out["K"][i].shape == (3, 3) and out["depth_metric"][i].shape == img.shape[:2]
        assert out["depth_rel"][i].shape == img.shape[:2] and out["depth_rel_kind"][i] == "affine_invariant_disparity"
    assert set(json.loads(out["provenance"][0])) == {"intrinsics", "relative_depth"}
    assert not list((tmp_path / "out" / "_crashes").glob("*.json"))
