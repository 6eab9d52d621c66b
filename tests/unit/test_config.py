"""Config loading: typed, strict, with messages that name the field and the fix."""

import json
import re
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


def test_a_whole_config_rule_names_its_field_first():
    raw = _with()
    del raw["stages"]["intrinsics"]
    with pytest.raises(ConfigError) as e:
        load_config(raw)
    assert str(e.value) == (  # QA: it read "<top>: stages.intrinsics is required"
        "invalid config:\n  stages.intrinsics is required: use `{backend: default_fov}` for an explicit FoV prior"
    )


def test_wrong_type_names_field_and_value():
    with pytest.raises(ConfigError) as e:
        load_config(_with(stages__metric_depth__batch_size="eight"))
    assert "stages.metric_depth.batch_size" in str(e.value) and "'eight'" in str(e.value)


@pytest.mark.parametrize(
    "field, value",
    [("filters__near_m", True), ("filters__min_points", True), ("ray__num_cpus", True), ("fusion__trim", False),
     ("stages__metric_depth__batch_size", False), ("decode__resize_above_pixels", True)],
)  # fmt: skip
def test_a_boolean_where_a_number_belongs_is_refused(field, value):
    """pydantic reads true as 1: YAML's `near_m: yes` loaded as 1 m and `min_points: true` as 1 (QA)."""
    with pytest.raises(ConfigError) as e:
        load_config(_with(**{field: value}))
    assert f"{field.replace('__', '.')}: takes no boolean" in str(e.value)
    # Booleans inside options and storage_options are values of their own (the backends judge them).
    assert load_config(_with(storage_options={"anon": True})).storage_options == {"anon": True}


def test_storage_retries_stay_below_the_stall_timeout():
    """A run waiting for its object store must not be called stalled first: the default retry window
    follows a short stall_timeout_s; an explicit one at or above it is refused."""
    assert load_config(_with(ray={"stall_timeout_s": 120})).ray.storage_retry_s == 60
    assert load_config(_with()).ray.storage_retry_s == 300
    with pytest.raises(ConfigError, match=r"ray.storage_retry_s \(120\) must be below ray.stall_timeout_s \(120\)"):
        load_config(_with(ray={"stall_timeout_s": 120, "storage_retry_s": 120}))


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
    # 0.5 CPU left runs no decode/lift/write task (1 CPU each): the run hung until its stall timeout (QA)
    raw["stages"]["metric_depth"]["resources"] = {"num_cpus": 0.5, "concurrency": 3}
    [p] = load_config(raw).resource_problems(cpus=2, gpus=0)
    assert "reserve 1.5 CPUs of 2: the 0.5 left cannot run a decoding, lifting or writing task" in p
    raw["stages"]["metric_depth"]["resources"] = {"num_cpus": 0.5, "concurrency": 2}
    assert load_config(raw).resource_problems(cpus=2, gpus=0) == []
    raw["stages"]["metric_depth"]["resources"] = {"num_gpus": 1.5}
    with pytest.raises(ConfigError, match="whole number"):
        load_config(raw)


def test_a_source_without_type_says_which_types_exist():
    with pytest.raises(ConfigError, match="source: needs `type:` — one of folder, coco, manifest, index"):
        load_config({"source": {"path": "x"}, "output": "o", "stages": {"metric_depth": {"backend": "fake"}}})


# ---------------------------------------------------------------- stage options
def test_an_option_the_backend_does_not_read_fails_at_load_with_a_suggestion():
    with pytest.raises(ConfigError) as e:
        load_config(_with(stages__intrinsics={"backend": "default_fov", "options": {"fov": 90}}))
    assert (
        "stages.intrinsics.options: unknown option 'fov' for backend default_fov (did you mean 'fov_deg'?); "
        "its options: axis, fov_deg"
    ) in str(e.value)
    with pytest.raises(
        ConfigError, match=r"unknown option 'fallback_fov' for backend exif \(did you mean 'fallback_fov_deg'"
    ):
        load_config(_with(stages__intrinsics={"backend": "exif", "options": {"fallback_fov": 50}}))
    with pytest.raises(ConfigError) as e:
        load_config(_with(stages__gravity={"backend": "floor_plane", "options": {"max_sid": 1, "foo": 2}}))
    assert "unknown option 'max_sid' for backend floor_plane; it takes no options" in str(e.value)
    assert "unknown option 'foo' for backend floor_plane" in str(e.value)
    # model backends declare theirs; `provided` reads none; --set writes are checked the same way
    with pytest.raises(ConfigError, match=r"unknown option 'dtyp' for backend metric3d \(did you mean 'dtype'\?\)"):
        load_config(_with(stages__metric_depth={"backend": "metric3d", "options": {"dtyp": "float16"}}))
    with pytest.raises(ConfigError, match="unknown option 'device' for backend provided; it takes no options"):
        load_config(_with(stages__gravity={"backend": "provided", "options": {"device": "cpu"}}))
    with pytest.raises(ConfigError, match="unknown option 'fov'"):
        load_config(_with(stages__intrinsics={"backend": "default_fov"}), ["stages.intrinsics.options.fov=90"])
    ok = load_config(_with(stages__intrinsics={"backend": "default_fov", "options": {"fov_deg": 90, "axis": "y"}}))
    assert ok.stages.intrinsics.options == {"fov_deg": 90, "axis": "y"}


def test_every_declared_option_of_every_backend_loads():
    from operators.stages.models import backend_options
    from pipeline.config import BACKENDS

    for stage, backends in BACKENDS.items():
        for backend in backends:
            names = backend_options(stage, backend)
            spec = {
                "backend": backend,
                "column": None if "value" in names else "c",  # a fixed value excludes a column
                "kind": "scale_invariant_depth" if stage == "relative_depth" else None,
            }
            spec["options"] = {
                k: VALID_OPTION.get((stage, k), VALID_OPTION.get((backend, k), [0, 1, 0])) for k in names
            }
            cfg = load_config(_with(**{f"stages__{stage}": spec}))
            assert set(getattr(cfg.stages, stage).options) == names


# A value each checked option accepts (others, a model backend's, are the backend's to judge).
VALID_OPTION = {
    ("relative_depth", "kind"): "scale_invariant_depth",
    ("intrinsics", "fov_deg"): 60,
    ("intrinsics", "fallback_fov_deg"): 60,
    ("intrinsics", "axis"): "x",
    ("intrinsics", "value"): [500, 500, 32, 24],
    ("metric_depth", "delay_s"): 0,
    ("metric_depth", "rel_noise"): 0.05,
    ("metric_depth", "blur_px"): 1.5,
    ("metric_depth", "bias"): 1.0,
    ("relative_depth", "scale"): 3.0,
    ("relative_depth", "shift"): 0.0,
    ("gravity", "noise_deg"): 2.0,
    # the onnx backend's, in every stage
    ("onnx", "input_size"): [518, 518],
    ("onnx", "resize"): "pad",
    ("onnx", "multiple_of"): 14,
    ("onnx", "max_side"): 1024,
    ("onnx", "std"): [0.2, 0.2, 0.2],
    ("onnx", "fov_axis"): "x",
    ("onnx", "valid_threshold"): 0.5,
    ("onnx", "depth"): "metric",
    # the hf backends' (depth models and SAM)
    ("hf", "dtype"): "float32",
    ("hf", "input_size"): 518,
    ("hf", "max_boxes_per_call"): 64,
    ("hf", "images_per_call"): 4,
    ("hf", "mask_threshold"): 0.0,
}


@pytest.mark.parametrize(
    "stage, backend, options, message",
    [
        ("intrinsics", "default_fov", {"fov_deg": "abc"}, "intrinsics.options.fov_deg: must be a number, got 'abc'"),
        ("intrinsics", "default_fov", {"fov_deg": 0}, "stages.intrinsics.options.fov_deg: must be in (0, 170], got 0"),
        ("intrinsics", "default_fov", {"axis": "z"}, "intrinsics.options.axis: must be one of 'x', 'y', 'diagonal'"),
        ("intrinsics", "exif", {"fallback_fov_deg": 200}, "fallback_fov_deg: must be in (0, 170], got 200"),
        ("intrinsics", "input", {"value": [500, 500, 32]}, "stages.intrinsics.options.value: intrinsics must be"),
        ("gravity", "input", {"value": [0, 0, 0]}, "stages.gravity.options.value: value must be a finite non-zero"),
        ("gravity", "fake", {"value": [0, 1]}, "stages.gravity.options.value: value must be a 3-vector"),
        # an up vector, refused per image before: validate passed it and every image failed (QA)
        ("gravity", "input", {"value": [0, -1, 0]}, "stages.gravity.options.value: value [0.0, -1.0, 0.0] points up"),
        ("metric_depth", "fake", {"rel_noise": -0.1}, "options.rel_noise: must be in [0, 0.333333), got -0.1"),
        ("relative_depth", "fake", {"kind": "disparity"}, "stages.relative_depth.options.kind: must be one of"),
    ],
)  # fmt: skip
def test_weightless_option_values_are_checked_at_load(stage, backend, options, message):
    """Values the backend would refuse or misread fail at load, naming the field: `fov_deg: abc`
    failed in the workers with a traceback, `fov_deg: 0` failed every image at run time."""
    spec = {"backend": backend, "options": options}
    if stage == "relative_depth":
        spec["kind"] = "scale_invariant_depth"
    with pytest.raises(ConfigError) as e:
        load_config(_with(**{f"stages__{stage}": spec}))
    assert message in str(e.value)
    with pytest.raises(ConfigError, match=re.escape(message)):  # the same through --set
        key, value = next(iter(options.items()))
        load_config(
            _with(**{f"stages__{stage}": {**spec, "options": {}}}),
            [f"stages.{stage}.options.{key}={json.dumps(value)}"],
        )


def test_documented_option_names_are_declared_by_a_backend():
    """`options.NAME` in the README and docs must be an option some backend reads."""
    import re

    from operators.stages.models import backend_options
    from pipeline.config import BACKENDS

    declared = {n for stage, backends in BACKENDS.items() for b in backends for n in backend_options(stage, b)}
    texts = [REPO / "README.md", *(REPO / "docs").glob("*.md"), *(REPO / "configs").glob("*.yaml")]
    documented = {m for f in texts for m in re.findall(r"(?<!storage_)options\.(\w+)", f.read_text(encoding="utf-8"))}
    assert documented and documented <= declared, sorted(documented - declared)


# ---------------------------------------------------------------- local model paths
@pytest.mark.parametrize("model", ["nope.onnx", "./missing/weights", "../nope/model.pt", "/nope/lift3d/m.safetensors",
                                   "~/lift3d-no-such-folder", "ckpt/last.CKPT", "w.pth"])  # fmt: skip
def test_a_model_spelled_as_a_local_path_must_exist(tmp_path, monkeypatch, model):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as e:
        load_config(_with(stages__metric_depth={"backend": "onnx", "model": model}))
    assert (
        f"stages.metric_depth.model: no such file or folder {model!r} (a local path; a hub id looks like org/name)"
        in str(e.value)
    )
    with pytest.raises(ConfigError, match="no such file or folder"):
        load_config(_with(), ["stages.metric_depth.backend=onnx", f"stages.metric_depth.model={model}"])
    # Commands that only read a run's outputs (status, report, export of a config) do not need them.
    stage = {"backend": "onnx", "model": model}
    assert load_config(_with(stages__metric_depth=stage), check_model_paths=False).stages.metric_depth.model == model


def test_a_local_model_of_the_wrong_kind_is_refused_at_load(tmp_path, monkeypatch):
    """hf loads a checkpoint folder, onnx one file: the model actor said "folder does not exist" of a
    file and "file not found" of a folder, after Ray had started (QA)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "conv.onnx").write_bytes(b"x")
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(ConfigError, match=r"'./conv.onnx' is a file; backend hf loads a folder .*backend onnx\)"):
        load_config(_with(stages__metric_depth={"backend": "hf", "model": "./conv.onnx"}))
    with pytest.raises(ConfigError, match=r"'./ckpt' is a folder; backend onnx loads an exported .onnx file"):
        load_config(_with(stages__metric_depth={"backend": "onnx", "model": "./ckpt"}))
    assert load_config(_with(stages__metric_depth={"backend": "hf", "model": "./ckpt"})).stages.metric_depth
    assert load_config(_with(stages__metric_depth={"backend": "onnx", "model": "./conv.onnx"})).stages.metric_depth


def test_path_options_must_exist_and_hash_and_ship_absolute(tmp_path, monkeypatch):
    """`options.hub_dir` (always a folder) and a GeoCalib `options.weights` spelled as a path are local
    paths like `model`: checked at load, hashed and shipped absolute. `weights: pinhole` is a name."""
    from pipeline.config import RunConfig
    from pipeline.submit import resolved_for_cluster

    monkeypatch.chdir(tmp_path)
    metric = {"backend": "metric3d", "model": "metric3d_vit_small", "options": {"hub_dir": "clones/Metric3D"}}
    with pytest.raises(ConfigError) as e:
        load_config(_with(stages__metric_depth=metric))
    assert "stages.metric_depth.options.hub_dir: no such file or folder 'clones/Metric3D' (a local path)" in str(
        e.value
    )
    gravity = {"backend": "geocalib", "options": {"weights": "./ckpt/geocalib.tar"}}
    with pytest.raises(ConfigError, match="stages.gravity.options.weights: no such file or folder"):
        load_config(_with(stages__gravity=gravity))
    assert load_config(_with(stages__metric_depth=metric), check_model_paths=False)  # status/report/export/submit
    named = load_config(_with(stages__gravity={"backend": "geocalib", "options": {"weights": "distorted"}}))
    assert resolved_for_cluster(named)["stages"]["gravity"]["options"]["weights"] == "distorted"

    (tmp_path / "clones" / "Metric3D").mkdir(parents=True)
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "geocalib.tar").write_bytes(b"x")
    rel = load_config(_with(stages__metric_depth=metric, stages__gravity=gravity))
    absolute = load_config(
        _with(
            stages__metric_depth={**metric, "options": {"hub_dir": str(tmp_path / "clones/Metric3D")}},
            stages__gravity={**gravity, "options": {"weights": str(tmp_path / "ckpt/geocalib.tar")}},
        )
    )
    assert config_hash(rel) == config_hash(absolute)
    shipped = resolved_for_cluster(rel)
    assert shipped["stages"]["metric_depth"]["options"]["hub_dir"] == str(tmp_path / "clones" / "Metric3D")
    assert shipped["stages"]["gravity"]["options"]["weights"] == str(tmp_path / "ckpt" / "geocalib.tar")
    assert config_hash(RunConfig.model_validate(shipped)) == config_hash(rel)
    assert rel.stages.metric_depth.options["hub_dir"] == "clones/Metric3D"  # the config itself is left as written
    # A root started with a relative hub_dir before the rule carries the hash of it as written.
    assert config_hash(rel, models_as_spelled=True) != config_hash(rel)


def test_hub_ids_bare_names_urls_and_existing_paths_load(tmp_path, monkeypatch):
    from pipeline.config import RunConfig, model_path

    monkeypatch.chdir(tmp_path)
    for stage in (
        {"backend": "hf", "model": "org/not-here-Metric-hf"},  # a hub id that is no folder here
        {"backend": "metric3d", "model": "metric3d_vit_small"},
        {"backend": "onnx", "model": "s3://bucket/model.onnx"},
        {"backend": "onnx", "model": "https://host/weights/model.onnx"},
        {"backend": "moge", "model": "Ruicheng/moge-2-vitl-normal"},
    ):
        assert load_config(_with(stages__metric_depth=stage)).stages.metric_depth.model == stage["model"]
    (tmp_path / "model.onnx").write_bytes(b"onnx")
    (tmp_path / "ckpt").mkdir()
    for spelled in ("model.onnx", "./model.onnx", str(tmp_path / "model.onnx"), "ckpt/../model.onnx"):
        load_config(_with(stages__metric_depth={"backend": "onnx", "model": spelled}))
    load_config(_with(stages__metric_depth={"backend": "hf", "model": "./ckpt"}))
    # a bare weights file name is a local path too: hashed and shipped absolute like ./model.onnx
    bare = load_config(_with(stages__metric_depth={"backend": "onnx", "model": "model.onnx"}))
    dotted = load_config(_with(stages__metric_depth={"backend": "onnx", "model": "./model.onnx"}))
    assert model_path("model.onnx") == str(tmp_path / "model.onnx") and config_hash(bare) == config_hash(dotted)
    # A root's run.json is validated without the check: `lift3d status` may run on another machine.
    raw = _with(stages__metric_depth={"backend": "onnx", "model": "/elsewhere/model.onnx"})
    assert RunConfig.model_validate(raw).stages.metric_depth.model == "/elsewhere/model.onnx"


# ---------------------------------------------------------------- --set values
def test_set_values_that_yaml_would_cut_or_retype_stay_the_text_written():
    cfg = load_config(_with(), ["output=out/a #b", "source.path=weird dir #1", "source.dataset=1.10"])
    assert (cfg.output, cfg.source.path, cfg.source.dataset) == ("out/a #b", "weird dir #1", "1.10")
    cfg = load_config(_with(), ["source.path=no", "output=2024"])
    assert (cfg.source.path, cfg.output) == ("no", "2024")
    for word in ("yes", "off", "true", "2024-01-01", "#1"):
        assert load_config(_with(), [f"output={word}"]).output == word
    assert load_config(_with(), ['output="run #2"']).output == "run #2"  # quoted: YAML keeps the '#'
    assert load_config(_with(), ["source.dataset=@home"]).source.dataset == "@home"  # not YAML: the text
    for text in ("&a x", "*b", "!c d"):  # YAML's anchor, alias, tag: `&a x` was read as `x` (QA)
        assert load_config(_with(), [f"output={text}"]).output == text


def test_set_values_still_read_as_yaml_where_the_field_takes_them():
    cfg = load_config(
        _with(stages__relative_depth={"backend": "fake", "column": "depth"}),
        [
            "ray.num_cpus=4",
            "stages.relative_depth=null",
            "stages.gravity.backend=input",
            "stages.gravity.options.value=[0,1,0]",
            "filters.far_m=20",
            "filters.edge_rtol=null",
            "limit=10",
        ],
    )
    assert cfg.ray.num_cpus == 4 and cfg.stages.relative_depth is None and cfg.filters.far_m == 20.0
    assert cfg.stages.gravity.options == {"value": [0, 1, 0]} and cfg.filters.edge_rtol is None and cfg.limit == 10
    # options take any type: a YAML bool stays a bool there (`no` as the string would be truthy)
    moge = {"backend": "moge", "model": "Ruicheng/moge-2-vitl-normal"}
    cfg = load_config(_with(stages__metric_depth=moge), ["stages.metric_depth.options.use_known_fov=no"])
    assert cfg.stages.metric_depth.options == {"use_known_fov": False}


def test_set_values_that_cannot_be_taken_literally_are_named():
    with pytest.raises(ConfigError, match=r"' #' starts a YAML comment"):
        load_config(_with(), ["stages.gravity.backend=input", "stages.gravity.options.value=[0,1,0] #up"])
    with pytest.raises(ConfigError, match=r"--set stages.metric_depth.batch_size: the value '\[0,' is not valid YAML"):
        load_config(_with(), ["stages.metric_depth.batch_size=[0,"])
    with pytest.raises(ConfigError) as e:
        load_config(_with(), ["stages.metric_depth.batch_size=eight"])
    assert "stages.metric_depth.batch_size: " in str(e.value)
    assert "(from --set stages.metric_depth.batch_size=eight)" in str(e.value)
    with pytest.raises(ConfigError, match=r"limit: .*\(from --set limit=no\)"):
        load_config(_with(), ["limit=no"])  # a number field: `no` is neither a number nor a string it takes


def test_set_text_that_yaml_reads_as_a_mapping_is_kept_where_a_string_is_wanted():
    cfg = load_config(_with(), ["output=out/exp: v2"])
    assert cfg.output == "out/exp: v2"
    assert load_config(_with(), ["stages.gravity.options={}"]).stages.gravity.options == {}  # a mapping still works


FOLDER = {"type": "folder", "path": "imgs"}


def test_a_list_spelled_as_one_is_judged_as_that_list():
    """`--set source.extensions=[]` was retried as the text '[]' and refused as "should be a valid list"."""
    with pytest.raises(
        ConfigError, match=r"source.extensions: lists no extension.*\(from --set source.extensions=\[\]\)"
    ):
        load_config(_with(source=FOLDER), ["source.extensions=[]"])
    with pytest.raises(ConfigError, match=r"source.extensions: holds an empty extension"):
        load_config(_with(source=FOLDER), ['source.extensions=[".jpg", ""]'])
    assert load_config(_with(source=FOLDER), ["source.extensions=[.jpg, .heic]"]).source.extensions == [".jpg", ".heic"]


def test_validate_refuses_what_run_would_refuse():
    """`lift3d validate` exists to check a config before a run: an empty output and an empty (or
    all-matching) extension list passed it, then failed the run (QA)."""
    for output in ("", "  "):
        with pytest.raises(ConfigError, match="output: is empty: give a local folder or an fsspec URL"):
            load_config(_with(output=output))
    with pytest.raises(ConfigError, match="source.extensions: lists no extension"):
        load_config(_with(source={**FOLDER, "extensions": []}))
    with pytest.raises(ConfigError, match="source.extensions: holds an empty extension"):
        load_config(_with(source={**FOLDER, "extensions": [".png", ""]}))


def test_a_key_given_twice_is_refused(tmp_path):
    """YAML keeps the last of two equal keys silently: the first `filters:` block was lost."""
    f = tmp_path / "dup.yaml"
    f.write_text(yaml.safe_dump(_with()) + "filters: {near_m: 0.5}\nfilters: {far_m: 3}\n")
    with pytest.raises(ConfigError, match="key 'filters' appears twice"):
        load_config(f)
    nested = tmp_path / "nested.yaml"
    nested.write_text("stages:\n  intrinsics: {backend: default_fov, backend: exif}\n")
    with pytest.raises(ConfigError, match="key 'backend' appears twice"):
        load_config(nested)


def test_config_differences_list_the_hashed_keys_that_differ():
    from pipeline.config import config_differences

    old = {
        "source": {"type": "folder", "path": "/d"},
        "stages": {"metric_depth": {"backend": "hf", "model": "a", "batch_size": 8, "options": {"dtype": "fp16"}}},
        "ray": {"num_cpus": 2},
        "output": "/o",
        "limit": None,
    }
    new = json.loads(json.dumps(old))
    new["stages"]["metric_depth"].update(batch_size=32, model="b", options={"dtype": "bf16"})
    new["ray"]["num_cpus"], new["output"], new["limit"] = 8, "/p", 10  # none of these is hashed
    assert config_differences(old, new) == [
        'stages.metric_depth.model: "a" → "b"',
        'stages.metric_depth.options.dtype: "fp16" → "bf16"',
    ]
    new["filters"] = {f"k{i}": i for i in range(12)}
    out = config_differences(old, new, limit=3)
    assert len(out) == 4 and out[-1] == "... and 11 more"
    # an empty mapping (or a stage that was off) against one with keys: only the keys' lines (QA: a false
    # `options: {} → null` line came first)
    old["stages"]["gravity"] = {"backend": "fake", "options": {}}
    new = json.loads(json.dumps(old))
    new["stages"]["gravity"]["options"] = {"value": [0, 1, 0]}
    new["stages"]["relative_depth"], old["stages"]["relative_depth"] = {"backend": "fake"}, None
    assert config_differences(old, new) == [
        "stages.gravity.options.value: null → [0, 1, 0]",
        'stages.relative_depth.backend: null → "fake"',
    ]
    assert config_differences(new, old) == [
        "stages.gravity.options.value: [0, 1, 0] → null",
        'stages.relative_depth.backend: "fake" → null',
    ]


# A root keeps the hash it was started with, and a run continues it only if the config hashes alike:
# a change to how the hash is computed would refuse every user's root. This pins it (paths as
# written, so the value does not depend on where the checkout is).
PINNED_CONFIG = {
    "source": {"type": "manifest", "path": "frames.jsonl"},
    "stages": {
        "intrinsics": {"backend": "input", "column": "K"},
        "relative_depth": {"backend": "fake", "batch_size": 4},
        "metric_depth": {"backend": "input", "column": "depth", "resources": {"num_cpus": 2}},
        "gravity": {"backend": "floor_plane"},
    },
    "fusion": {"method": "median_ratio"},
    "filters": {"near_m": 0.1, "far_m": 10.0},
    "output": "out/x",
    "ray": {"rows_per_block": 4},
}


def test_the_config_hash_of_a_fixed_config_never_changes():
    from pipeline.config import RunConfig

    assert config_hash(RunConfig.model_validate(PINNED_CONFIG), paths_as_spelled=True) == PINNED_HASH


PINNED_HASH = "8e38f4e0bee70ebb"  # the same before and after config_hash was split into hashed_part


def test_a_field_added_later_changes_no_hash_while_it_keeps_the_old_behaviour():
    """LATER_FIELDS: filters.min_points came after roots were written. At its default (what lift3d
    did before: any point commits) it is left out of the hash, so those roots continue; set, it
    differs like any other output-changing field, and a refusal names the old behaviour."""
    from pipeline.config import LATER_FIELDS, RunConfig, config_differences

    assert LATER_FIELDS["filters.min_points"] == RunConfig.model_validate(PINNED_CONFIG).filters.min_points
    raw = json.loads(json.dumps(PINNED_CONFIG))
    raw["filters"]["min_points"] = 1
    assert config_hash(RunConfig.model_validate(raw), paths_as_spelled=True) == PINNED_HASH
    raw["filters"]["min_points"] = 100
    assert config_hash(RunConfig.model_validate(raw), paths_as_spelled=True) != PINNED_HASH
    old = RunConfig.model_validate(PINNED_CONFIG).model_dump(mode="json")
    del old["filters"]["min_points"]  # a run.json written before the field existed
    new = RunConfig.model_validate(raw).model_dump(mode="json")
    assert config_differences(old, new) == ["filters.min_points: 1 → 100"]
    assert config_differences(old, RunConfig.model_validate(PINNED_CONFIG).model_dump(mode="json")) == []


def test_an_empty_storage_options_key_is_no_options():
    """`storage_options:` with nothing under it is YAML null: 'Input should be a valid dictionary' (QA)."""
    from pipeline.config import RunConfig

    raw = dict(PINNED_CONFIG, storage_options=None)
    cfg = RunConfig.model_validate(raw)
    assert cfg.storage_options == {} and config_hash(cfg, paths_as_spelled=True) == PINNED_HASH


def test_exponent_numbers_read_as_numbers_in_files_and_set(tmp_path):
    """YAML 1.1 reads `1e9` as text (its floats need a dot and a signed exponent), so a backend
    option set to 1e9 failed as "must be a number, got '1e9'" (QA); a text field keeps the text."""
    fake = {"backend": "fake", "column": "depth"}
    cfg = load_config(_with(stages__metric_depth=fake), ["stages.metric_depth.options.blur_px=1e9", "output=1e5"])
    assert cfg.stages.metric_depth.options == {"blur_px": 1e9} and cfg.output == "1e5"
    path = tmp_path / "c.yaml"
    raw = _with(stages__metric_depth={**fake, "options": {"blur_px": "BLUR", "bias": "BIAS"}})
    path.write_text(yaml.safe_dump(raw).replace("BLUR", "2.5E-1").replace("BIAS", "1e0"))
    assert load_config(path).stages.metric_depth.options == {"blur_px": 0.25, "bias": 1.0}
    with pytest.raises(ConfigError, match=r"rel_noise: must be in \[0, 0.333333\), got 0.5"):
        load_config(_with(stages__metric_depth=fake), ["stages.metric_depth.options.rel_noise=0.5"])


def test_the_kind_of_a_local_hf_checkpoint_is_read_from_its_config_json(tmp_path, monkeypatch):
    """A relative Depth Anything in a folder whose name does not say so (`models/da_rel`) passed with a
    depth method; every image then failed with 'calibration method ... does not fit' (QA)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models" / "da_rel").mkdir(parents=True)
    (tmp_path / "models" / "da_rel" / "config.json").write_text(json.dumps({"model_type": "depth_anything"}))
    (tmp_path / "models" / "da_metric").mkdir()
    (tmp_path / "models" / "da_metric" / "config.json").write_text(
        json.dumps({"model_type": "depth_anything", "depth_estimation_type": "metric"})
    )

    def cfg(model, method, **stage):
        return _with(stages__relative_depth={"backend": "hf", "model": model, **stage}, fusion={"method": method})

    with pytest.raises(ConfigError, match=r"'median_ratio' cannot calibrate affine_invariant_disparity, which the"):
        load_config(cfg("./models/da_rel", "median_ratio"))
    assert load_config(cfg("./models/da_rel", "disparity_scale_shift")).fusion.method == "disparity_scale_shift"
    assert load_config(cfg("./models/da_metric", "median_ratio")).fusion.method == "median_ratio"
    with pytest.raises(ConfigError, match=r"kind 'scale_invariant_depth' configured, but './models/da_rel' predicts"):
        load_config(cfg("./models/da_rel", "median_ratio", kind="scale_invariant_depth"))
    # ...and by the hf backend's own rules, what each stage can be served by (QA: a SAM folder as
    # metric_depth passed validate, then failed in the actor)
    (tmp_path / "models" / "sam").mkdir()
    (tmp_path / "models" / "sam" / "config.json").write_text(json.dumps({"model_type": "sam"}))
    with pytest.raises(ConfigError, match=r"stages.metric_depth.model: hf model './models/sam' is a 'sam'; supported"):
        load_config(_with(stages__metric_depth={"backend": "hf", "model": "./models/sam"}))
    with pytest.raises(
        ConfigError, match=r"metric_depth.model: hf model './models/da_rel' is a relative Depth Anything"
    ):
        load_config(_with(stages__metric_depth={"backend": "hf", "model": "./models/da_rel"}))
    with pytest.raises(ConfigError, match=r"stages.intrinsics.model: .*predicts no camera"):
        load_config(_with(stages__intrinsics={"backend": "hf", "model": "./models/da_metric"}))
    assert load_config(_with(stages__metric_depth={"backend": "hf", "model": "./models/da_metric"}))
    with pytest.raises(ConfigError, match=r"stages.box_masks.model: sam backend: './models/da_metric' is a 'depth_"):
        load_config(_with(stages__box_masks={"backend": "hf", "model": "./models/da_metric"}))
    assert load_config(_with(stages__box_masks={"backend": "hf", "model": "./models/sam"}))
    # a root's config read where the folder is not (status, report): no check of it
    assert load_config(cfg("./models/da_rel", "median_ratio"), check_model_paths=False)


def test_a_fixed_value_and_a_column_exclude_each_other():
    """`gravity: {backend: input, column: g_cam, options: {value: [0, 1, 0]}}` lifted every row with the
    fixed value, its g_cam column unread (QA)."""
    stage = {"backend": "input", "column": "g_cam", "options": {"value": [0, 1, 0]}}
    with pytest.raises(ConfigError, match=r"stages.gravity: options.value .* and column 'g_cam' .* exclude each"):
        load_config(_with(stages__gravity=stage))
    assert load_config(_with(stages__gravity={"backend": "input", "options": {"value": [0, 1, 0]}}))
    assert load_config(_with(stages__gravity={"backend": "input", "column": "g_cam"}))


def test_an_object_store_url_missing_its_slashes_is_refused():
    """QA: `output: s3:/out/x` lifted into a local folder `s3:` under the working directory and exit 0, the
    user taking it for the bucket's (and their storage_options' credentials in a config that wrote locally)."""
    from pipeline.config import half_url, source_path_problems

    base = {"source": {"type": "folder", "path": "imgs"}, "output": "o"}
    for bad, fixed in [("s3:/out/x", "s3://out/x"), ("S3:out/x", "S3://out/x"), ("gs:/b/p", "gs://b/p")]:
        with pytest.raises(ConfigError, match=f"output: '{bad}' is not a URL .*did you mean '{fixed}'"):
            load_config({**base, "output": bad})
    for fine in ("s3://out/x", "/data/s3:/x", "out/s3:x", "C:/data", "file:/tmp/x", "memory://r"):
        assert half_url(fine) is None, fine
    from pipeline.config import FolderSource

    assert source_path_problems(FolderSource(path="s3:/src/imgs")) == [
        "source.path: 's3:/src/imgs' is not a URL (no // after 's3:'): did you mean 's3://src/imgs'?"
    ]


def test_a_set_inside_a_stage_the_config_has_off_says_how_to_turn_it_on():
    """`--set stages.relative_depth.batch_size=4` on a stage that is null read only
    "stages.relative_depth.backend: Field required" (QA)."""
    with pytest.raises(ConfigError) as e:
        load_config(_with(), ["stages.relative_depth.batch_size=4"])
    assert (
        "stages.relative_depth.backend: Field required: stages.relative_depth is off (null) in the config, so "
        "--set stages.relative_depth.batch_size=4 makes it a stage without a backend; add --set "
        "stages.relative_depth.backend=NAME to turn it on" in str(e.value)
    )
    with pytest.raises(ConfigError) as e:  # a stage written without a backend is the file's own slip
        load_config(_with(stages__relative_depth={"batch_size": 2}), ["stages.relative_depth.batch_size=4"])
    assert "is off (null)" not in str(e.value) and "stages.relative_depth.backend: Field required" in str(e.value)
    for odd in ([1, 2], "oops"):  # `stages:` no mapping: the config's error, not an AttributeError (review)
        with pytest.raises(ConfigError, match="stages: Input should be a valid dictionary"):
            load_config({**_with(), "stages": odd})
