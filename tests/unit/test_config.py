"""Config loading: typed, strict, with messages that name the field and the fix."""

from pathlib import Path

import pytest
import yaml

from pipeline.config import ConfigError, config_hash, load_config

REPO = Path(__file__).resolve().parents[2]
BASE = {
    "source": {"type": "manifest", "path": "frames.jsonl"},
    "stages": {
        "intrinsics": {"backend": "input", "column": "K"},
        "metric_depth": {"backend": "input", "column": "depth"},
        "gravity": {"backend": "floor_plane"},
    },
    "output": "out/x",
}


def _with(**patch):
    import copy

    raw = copy.deepcopy(BASE)
    for dotted, value in patch.items():
        node = raw
        *parents, last = dotted.split("__")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return raw


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_configs_load(path):
    cfg = load_config(path)
    assert cfg.stages.metric_depth is not None


def test_typo_key_is_named_with_a_suggestion(tmp_path):
    raw = _with()
    raw["stages"]["metric_depth"]["batch_szie"] = 4
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError) as e:
        load_config(f)
    msg = str(e.value)
    assert "stages.metric_depth.batch_szie" in msg and "did you mean 'batch_size'" in msg


def test_wrong_type_names_field_and_value():
    with pytest.raises(ConfigError) as e:
        load_config(_with(stages__metric_depth__batch_size="eight"))
    assert "stages.metric_depth.batch_size" in str(e.value) and "'eight'" in str(e.value)


def test_unknown_top_level_key_and_source_key():
    raw = _with()
    raw["outptu"] = "x"
    raw["source"]["pth"] = "y"
    with pytest.raises(ConfigError) as e:
        load_config(raw)
    assert "outptu" in str(e.value) and "did you mean 'output'" in str(e.value)
    assert "source.pth" in str(e.value) and "did you mean 'path'" in str(e.value)


def test_unknown_backend_lists_available():
    with pytest.raises(ConfigError, match="available: input, floor_plane, fake, provided"):
        load_config(_with(stages__gravity__backend="geocalibb"))


def test_cross_field_rules_fail_at_load():
    raw = _with()
    raw["stages"]["metric_depth"] = None
    with pytest.raises(ConfigError, match="metric_depth is required"):
        load_config(raw)
    raw = _with(stages__relative_depth={"backend": "input", "column": "rel", "kind": "affine_invariant_disparity"})
    with pytest.raises(ConfigError, match="disparity_scale_shift"):
        load_config(raw)  # the default mean_ratio cannot calibrate disparity
    raw["fusion"] = {"method": "disparity_scale_shift"}
    assert load_config(raw).fusion.method == "disparity_scale_shift"
    with pytest.raises(ConfigError, match="needs `column:`"):
        load_config(_with(stages__metric_depth={"backend": "input"}))
    with pytest.raises(ConfigError, match="far_m"):
        load_config(_with(filters={"near_m": 5, "far_m": 1}))


def test_overrides_and_their_errors():
    cfg = load_config(_with(), ["stages.metric_depth.batch_size=3", "filters.edge_rtol=null", "output=s3://b/p"])
    assert cfg.stages.metric_depth.batch_size == 3 and cfg.filters.edge_rtol is None and cfg.output == "s3://b/p"
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_config(_with(), ["stages.metric_depth.batch_size"])


def test_hash_is_stable_and_ignores_performance_knobs():
    a = load_config(_with())
    b = load_config(_with(), ["stages.metric_depth.batch_size=32", "ray.num_cpus=4", "output=elsewhere"])
    c = load_config(_with(), ["filters.far_m=20"])
    assert config_hash(a) == config_hash(b) == config_hash(load_config(_with()))
    assert config_hash(a) != config_hash(c)


def test_hash_does_not_depend_on_how_local_paths_are_spelled(tmp_path, monkeypatch):
    from pipeline.config import RunConfig
    from pipeline.submit import resolved_for_cluster

    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    relative = load_config(_with())
    h = config_hash(relative)
    for spelling in (str(tmp_path / "frames.jsonl"), "./frames.jsonl", "sub/../frames.jsonl"):
        assert config_hash(load_config(_with(source__path=spelling))) == h
    # `lift3d submit` sends the cluster absolute paths; the job must hash what submit recorded
    assert config_hash(RunConfig.model_validate(resolved_for_cluster(relative))) == h
    coco = {"type": "coco", "annotations": "ann/c.json", "images": "imgs"}
    spelled_abs = {"type": "coco", "annotations": str(tmp_path / "ann/c.json"), "images": f"{tmp_path}/imgs/"}
    assert config_hash(load_config(_with(source=coco))) == config_hash(load_config(_with(source=spelled_abs)))
    assert config_hash(load_config(_with(source__path="s3://b/frames.jsonl"))) != h  # URLs are not local paths
    # Roots started with absolute paths (or through submit) keep the hash they were started with.
    absolute = load_config(_with(source__path=str(tmp_path / "frames.jsonl")))
    assert config_hash(absolute, paths_as_spelled=True) == h
    assert config_hash(relative, paths_as_spelled=True) != h


def test_local_model_paths_hash_and_ship_absolute(tmp_path, monkeypatch):
    from pipeline.config import RunConfig
    from pipeline.submit import resolved_for_cluster

    monkeypatch.chdir(tmp_path)
    (tmp_path / "weights" / "da").mkdir(parents=True)
    stage = {"backend": "hf", "model": "weights/da", "kind": "scale_invariant_depth"}
    rel = load_config(_with(stages__relative_depth=stage))
    absolute = load_config(_with(stages__relative_depth={**stage, "model": str(tmp_path / "weights/da")}))
    assert config_hash(rel) == config_hash(absolute)
    shipped = resolved_for_cluster(rel)
    assert shipped["stages"]["relative_depth"]["model"] == str(tmp_path / "weights" / "da")
    assert config_hash(RunConfig.model_validate(shipped)) == config_hash(rel)
    # A hub id is not a path here: kept as written, and it still changes the hash.
    hub = load_config(_with(stages__relative_depth={**stage, "model": "depth-anything/Depth-Anything-V2-Small-hf"}))
    assert resolved_for_cluster(hub)["stages"]["relative_depth"]["model"] == "depth-anything/Depth-Anything-V2-Small-hf"
    assert config_hash(hub) != config_hash(rel)
    (tmp_path / "metric3d_vit_small").mkdir()  # a bare name is a hub/version name even if a folder has it
    m3d = load_config(_with(stages__metric_depth={"backend": "metric3d", "model": "metric3d_vit_small"}))
    assert resolved_for_cluster(m3d)["stages"]["metric_depth"]["model"] == "metric3d_vit_small"
    # Roots started before the rule (source absolute, model as written) keep their hash.
    assert config_hash(rel, models_as_spelled=True) != config_hash(rel)
    assert config_hash(absolute, models_as_spelled=True) == config_hash(rel)


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("source: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_impossible_resource_requests_are_named():
    raw = _with(
        stages__metric_depth={"backend": "metric3d", "model": "metric3d_vit_small", "resources": {"num_gpus": 1}}
    )
    cfg = load_config(raw)
    [p] = cfg.resource_problems(cpus=2, gpus=0)
    assert "stages.metric_depth.resources.num_gpus=1.0" in p and "set it to 0" in p
    raw["stages"]["metric_depth"]["resources"] = {"num_gpus": 0.5, "concurrency": 3}
    assert "need 1.5 GPUs" in load_config(raw).resource_problems(cpus=8, gpus=1)[0]
    raw["stages"]["metric_depth"]["resources"] = {"num_cpus": 2}
    assert "nothing is left" in load_config(raw).resource_problems(cpus=2, gpus=0)[0]
    raw["stages"]["metric_depth"]["resources"] = {"num_gpus": 1.5}
    with pytest.raises(ConfigError, match="whole number"):
        load_config(raw)


def test_a_source_without_type_says_which_types_exist():
    with pytest.raises(ConfigError, match="source: needs `type:` — one of folder, coco, manifest, index"):
        load_config({"source": {"path": "x"}, "output": "o", "stages": {"metric_depth": {"backend": "fake"}}})
