"""The install commands a missing backend prints are the ones docs/install-models.md gives (QA:
the hints left out `--no-deps`, which pulls a second OpenCV in, and named a `lift3d` package that
is not on PyPI, so that whoever published one would be installed instead), and a model that will
not load ends a run with one line saying why."""

import re
from pathlib import Path

import pytest
from PIL import Image

from operators.backends import geocalib, hf, perspective_fields, sam
from operators.backends.base import BackendUnavailable

DOC = (Path(__file__).resolve().parents[2] / "docs" / "install-models.md").read_text()


def _first_command(section: str) -> str:
    body = DOC.split(f"## {section}", 1)[1]
    return re.search(r"```bash\n(.+?)\n", body).group(1).strip()


def test_git_installs_are_hinted_as_the_doc_gives_them():
    assert _first_command("GeoCalib") in geocalib.HINT
    assert _first_command("PerspectiveFields") in perspective_fields.HINT
    for hint in (geocalib.HINT, perspective_fields.HINT):
        assert "--no-deps" in hint and "docs/install-models.md" in hint


def test_the_hf_extra_is_installed_from_the_checkout_not_from_pypi():
    for hint in (hf.HINT, sam._HINT):
        assert "lift3d[" not in hint and "pip install -e '.[hf]'" in hint


def _geocalib_config(tmp_path, **gravity):
    from pipeline.config import RunConfig

    (tmp_path / "imgs").mkdir(exist_ok=True)
    return RunConfig.model_validate(
        {
            "source": {"type": "folder", "path": str(tmp_path / "imgs")},
            "stages": {
                "intrinsics": {"backend": "default_fov"},
                "metric_depth": {"backend": "crashtest"},  # a model backend that needs nothing
                "gravity": {"backend": "geocalib", **gravity},
            },
            "output": str(tmp_path / "out"),
        }
    )


def test_a_local_run_whose_model_package_is_missing_stops_before_ray_with_the_hint(tmp_path):
    """It used to start Ray, and each actor's start failed with a page of tracebacks, 15-40 s in."""
    import importlib.util

    import pytest

    from pipeline import runner
    from pipeline.config import ConfigError

    if importlib.util.find_spec("geocalib") is not None:
        pytest.skip("GeoCalib is installed here")
    cfg = _geocalib_config(tmp_path)
    line = f"stages.gravity (backend geocalib): geocalib is not installed; {geocalib.HINT}"
    assert runner.missing_backend_packages(cfg) == [line]
    with pytest.raises(ConfigError, match="geocalib is not installed; pip install --no-deps"):
        runner.run(cfg, progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything was written
    # A stage with its own runtime_env installs its packages in its workers: not checked here.
    assert runner.missing_backend_packages(_geocalib_config(tmp_path, runtime_env={"pip": ["geocalib"]})) == []


def test_the_command_says_it_in_one_line_at_once(tmp_path):
    import importlib.util

    import pytest

    if importlib.util.find_spec("geocalib") is not None:
        pytest.skip("GeoCalib is installed here")
    res, seconds = _lift3d_run(_geocalib_config(tmp_path), tmp_path)
    assert res.returncode == 2, res.stderr
    assert "geocalib is not installed" in res.stderr and "Traceback" not in res.stderr
    assert seconds < 60  # no Ray started


def _lift3d_run(cfg, tmp_path, **env):
    """(result, seconds) of `lift3d run` of cfg in a fresh process with env added (RAY_ADDRESS and
    TRANSFORMERS_OFFLINE dropped: a local run, online unless env says otherwise)."""
    import os
    import subprocess
    import sys
    import time

    import yaml

    (tmp_path / "run.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    environ = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "TRANSFORMERS_OFFLINE")}
    t = time.monotonic()
    res = subprocess.run(
        [sys.executable, "-m", "pipeline", "run", str(tmp_path / "run.yaml"), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**environ, **env},
    )
    return res, time.monotonic() - t


def _hub_config(tmp_path, model: str, **stage):
    from pipeline.config import RunConfig

    (tmp_path / "imgs").mkdir(exist_ok=True)
    return RunConfig.model_validate(
        {
            "source": {"type": "folder", "path": str(tmp_path / "imgs")},
            "stages": {
                "intrinsics": {"backend": "default_fov"},
                "metric_depth": {"backend": "hf", "model": model, **stage},
            },
            "output": str(tmp_path / "out"),
        }
    )


def test_an_offline_run_whose_hub_model_is_not_cached_stops_before_ray(tmp_path, monkeypatch):
    """HF_HUB_OFFLINE=1 (usual on cluster nodes) and a hub id the cache lacks: every model actor failed
    to start, ~130 lines of Ray's logs before the one line that says so (QA). Now refused before Ray
    starts, with the same message; a cached snapshot, a local folder or an online run pass."""

    from pipeline import runner

    model = "depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    cfg = _hub_config(tmp_path, model)
    (why,) = runner.offline_hub_models(cfg)
    assert why.startswith(f"metric_depth: cannot load hf model {model!r} (offline: HF_HUB_OFFLINE is set")
    assert f"`hf download {model}`" in why
    assert runner.offline_hub_models(_hub_config(tmp_path, model, runtime_env={"pip": ["x"]})) == []
    (tmp_path / "d").mkdir()
    monkeypatch.chdir(tmp_path)
    assert runner.offline_hub_models(_hub_config(tmp_path, "./d")) == []  # a local folder
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    assert runner.offline_hub_models(cfg) == []  # online: the actor downloads it
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "yes")
    assert len(runner.offline_hub_models(cfg)) == 1
    (tmp_path / "hub" / ("models--" + model.replace("/", "--")) / "snapshots" / "abc123").mkdir(parents=True)
    assert runner.offline_hub_models(cfg) == []  # cached

    (tmp_path / "hub2").mkdir()
    res, seconds = _lift3d_run(cfg, tmp_path, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(tmp_path / "hub2"))
    assert res.returncode == 1, res.stderr
    assert res.stderr.startswith(f"a model stage could not start: metric_depth: cannot load hf model {model!r}")
    assert "Traceback" not in res.stderr and len(res.stderr.splitlines()) == 2, res.stderr
    assert seconds < 60 and not (tmp_path / "out").exists()  # no Ray started, nothing written


def test_a_model_file_the_backend_cannot_start_ends_the_run_as_a_model_that_will_not_load(tmp_path):
    """A file that is no ONNX model (or a model of the wrong kind: a ValueError of the backend) killed the
    model actor in its constructor; the run ended with two tracebacks and exit 3, "a bug" (QA). It is a
    model that will not load: one line naming the stage and the cause, exit 1."""
    pytest.importorskip("onnxruntime")
    from pipeline.config import RunConfig
    from pipeline.runner import _start_stage

    fake = tmp_path / "photo.onnx"
    fake.write_bytes(b"\xff\xd8\xff\xe0 not a protobuf" * 20)
    spec = {"backend": "onnx", "model": str(fake), "options": {}}
    with pytest.raises(BackendUnavailable, match=r"^metric_depth: backend 'onnx' could not start: \w+: "):
        _start_stage("metric_depth", spec)

    (tmp_path / "imgs").mkdir()
    Image.new("RGB", (64, 48), (90, 120, 150)).save(tmp_path / "imgs" / "a.jpg")
    cfg = RunConfig.model_validate(
        {
            "source": {"type": "folder", "path": str(tmp_path / "imgs")},
            "stages": {"intrinsics": {"backend": "default_fov"}, "metric_depth": spec},
            "output": str(tmp_path / "out"),
        }
    )
    res, _ = _lift3d_run(cfg, tmp_path)
    assert res.returncode == 1, res.stderr[-3000:]
    assert "a model stage could not start: metric_depth: backend 'onnx' could not start: " in res.stderr
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr, res.stderr[-3000:]
