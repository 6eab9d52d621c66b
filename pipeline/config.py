"""Typed run configuration: YAML in, validated pydantic models out, with a stable hash.

Every field is documented; unknown keys are errors (with a "did you mean" hint), and so are
`options:` keys the stage's backend does not read; cross-field rules fail when the YAML loads,
not an hour into a run.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from operators.backends.base import MODEL_BACKENDS, TEST_BACKENDS
from operators.geometry.fusion import DEFAULT_METHOD_FOR_KIND, METHODS, METHODS_FOR_KIND, RELATIVE_KINDS
from operators.stages.models import backend_options, option_problems


class ConfigError(ValueError):
    """A configuration problem; the message names the field and the fix."""


class _StrictSource(BaseModel):
    # The sources' fields are text (which refuses a boolean already); pydantic allows no validator
    # on `type`, their discriminator, so they go without _Strict's.
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class _Strict(_StrictSource):
    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans(cls, value):
        # No field takes a boolean, but pydantic reads true as 1: YAML's `near_m: yes` was 1 m,
        # `min_points: true` was 1. (Booleans inside `options:` are the backends' to judge.)
        if isinstance(value, bool):
            raise ValueError(
                "takes no boolean (YAML reads unquoted true/false, yes/no and on/off as booleans; null leaves a "
                "setting unset or a stage off)"
            )
        return value


# ---------------------------------------------------------------- sources
class FolderSource(_StrictSource):
    """Every image under a local folder or fsspec URL."""

    type: Literal["folder"] = "folder"
    path: str = Field(
        description="Folder or URL (s3://, gs://, memory://) searched recursively for images. Local symlinked "
        "subfolders are followed, except links back into the folder, above it, or to a folder already read."
    )
    extensions: list[str] = Field(
        default=[".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff", ".ppm"],
        description="File extensions (case-insensitive) that count as images (add .gif for GIFs: an animated "
        "image is lifted from its first frame). One without a dot is an extension (`jpg` = `.jpg`); one with a "
        "dot is a name ending as written (`_rgb.png`).",
    )
    dataset: str | None = Field(default=None, description="Dataset name prefixed to image ids (default: folder name).")

    @field_validator("extensions")
    @classmethod
    def _some_extensions(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("lists no extension: no file would count as an image (e.g. ['.jpg', '.png'])")
        if any(not e for e in value):
            raise ValueError("holds an empty extension, which every file name ends with (e.g. ['.jpg', '.png'])")
        return value


class CocoSource(_StrictSource):
    """A COCO instances JSON plus its image root."""

    type: Literal["coco"] = "coco"
    annotations: str = Field(description="Path/URL of the COCO instances JSON.")
    images: str = Field(description="Folder/URL the JSON's file_name entries are relative to.")
    dataset: str | None = Field(default=None, description="Dataset name prefixed to image ids (default: JSON stem).")


class ManifestSource(_StrictSource):
    """A JSONL/CSV/Parquet table, one row per image (RGB-D datasets, predictions made elsewhere). A
    row that gives no image (a JSONL line that is no JSON, no `image`) or whose `image_id` is neither text nor an
    integer fails as `<dataset>/#row<n>`,
    n its place among the rows from 0, with its reason; the other rows are lifted."""

    type: Literal["manifest"] = "manifest"
    path: str = Field(description="JSONL, CSV or Parquet file; columns: image, optional image_id, depth, ...")
    categories: str | None = Field(
        default=None,
        description="JSON file with a COCO `categories` list (or a bare list) for `annotations`.",
    )
    dataset: str | None = Field(default=None, description="Dataset name prefixed to image ids (default: file stem).")


class IndexSource(_StrictSource):
    """Parquet shards written by `lift3d index` (million-image COCO/Objects365 runs)."""

    type: Literal["index"] = "index"
    path: str = Field(description="The folder/URL `lift3d index` wrote (index.json, shard-*.parquet).")


Source = Annotated[FolderSource | CocoSource | ManifestSource | IndexSource, Field(discriminator="type")]


# ---------------------------------------------------------------- stages
class Resources(_Strict):
    """What one worker of a stage reserves."""

    num_gpus: float = Field(default=0.0, ge=0, description="GPUs per actor (fractions share a GPU).")
    num_cpus: float = Field(default=1.0, gt=0, description="CPUs per worker.")
    concurrency: int = Field(default=1, ge=1, description="Actors in the stage's fixed-size pool.")

    @field_validator("num_gpus")
    @classmethod
    def _whole_above_one(cls, v: float) -> float:
        if v > 1 and v != int(v):
            raise ValueError(f"num_gpus above 1 must be a whole number (Ray cannot split {v} GPUs), got {v}")
        return v


WEIGHTLESS_BACKENDS: dict[str, tuple[str, ...]] = {
    "intrinsics": ("input", "exif", "default_fov", "fake"),
    "relative_depth": ("input", "fake", "provided"),
    "metric_depth": ("input", "fake", "provided"),
    "gravity": ("input", "floor_plane", "fake", "provided"),
    "box_masks": ("provided",),
}
TASK_BACKENDS = frozenset(b for names in WEIGHTLESS_BACKENDS.values() for b in names) | {"crashtest_task"}
"""Backends whose stage runs in the task steps, built per task (no actor pool, no resources of its own): the
weightless ones, and the test backend that kills its worker there."""
BACKENDS: dict[str, tuple[str, ...]] = {
    stage: names + tuple(sorted(MODEL_BACKENDS.get(stage, {}))) for stage, names in WEIGHTLESS_BACKENDS.items()
}
"""Backends per stage: the weightless ones, `provided` (filled by an earlier stage's backend that
computes several outputs at once) and the model backends registered in operators/backends."""


class StageConfig(_Strict):
    """One model stage: which backend computes it and how it is batched."""

    backend: str = Field(description="Backend name; see `lift3d doctor` for those available.")
    model: str | None = Field(default=None, description="Hub id, local path or URL of the weights.")
    column: str | None = Field(
        default=None,
        description=(
            "`input` backend: the source column to read. For the depth stages it names a file, read like "
            "`depth` (relative to a manifest); its scale is the row's `<column>_scale`, else `depth_scale` "
            "for an integer map (a float .npy of its own is metres), and a raw sensor file's encoding the row's "
            "`<column>_encoding` (`depth_encoding` for `depth`): linear (raw / scale, the default), "
            "sun_bitshift (SUN RGB-D PNGs) or nyu_disparity (NYU v2 raw .pgm, no scale)."
        ),
    )
    kind: str | None = Field(default=None, description="relative_depth: the map's kind when the backend cannot tell.")
    batch_size: int = Field(default=8, ge=1, description="Images per model call.")
    max_batch_pixels: int | None = Field(
        default=64_000_000, ge=1, description="Split a model call so its images hold at most this many pixels."
    )
    resources: Resources = Field(default_factory=Resources)
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="Backend-specific options: only the names the backend declares (others fail at load).",
    )
    actor_group: str | None = Field(
        default=None,
        description=(
            "Model stages with the same group run in one actor (one process holds their weights; the "
            "first stage's batch_size and resources apply). They must be consecutive model stages."
        ),
    )
    runtime_env: dict[str, Any] | None = Field(
        default=None,
        description="Ray runtime_env for this stage's workers (e.g. {pip: [...]}) when its packages clash with ours.",
    )


class Stages(_Strict):
    """The model stages, in pipeline order; null switches a stage off (not intrinsics, metric_depth)."""

    intrinsics: StageConfig | None = Field(
        default=None, description="K for each image. Required (`{backend: default_fov}` for an explicit FoV prior)."
    )
    relative_depth: StageConfig | None = Field(default=None, description="Fine geometry up to scale (and shift).")
    metric_depth: StageConfig | None = Field(
        default=None,
        description="Depth in metres. Required (a metric model, or `{backend: input, column: depth}` for "
        "sensor depth).",
    )
    gravity: StageConfig | None = Field(default=None, description="Gravity direction in the camera frame.")
    box_masks: StageConfig | None = Field(default=None, description="Box-prompted segmenter for boxes-only data.")

    @model_validator(mode="after")
    def _backends_exist(self) -> Stages:
        unknown_options = []
        for name, known in BACKENDS.items():
            stage = getattr(self, name)
            if stage is None:
                continue
            if stage.backend not in known:
                shown = [b for b in known if b not in TEST_BACKENDS]
                hint = (
                    f"; available: {', '.join(shown)}" if shown else " (no backend for this stage yet: set it to null)"
                )
                raise ValueError(f"stages.{name}.backend: unknown backend {stage.backend!r}{hint}")
            unknown_options += _unknown_options(name, stage)
        if unknown_options:
            raise ValueError("\n  ".join(unknown_options))
        return self


def column_problems(cfg: RunConfig) -> list[str]:
    """Stages that read a column of each source row (`input`, `fake`, unless given a constant
    `options.value`) when the source has no columns: only a manifest's rows carry them, so every
    image of a folder, COCO or index run would fail. Checked when a run plans (`lift3d eval`
    replaces the source with its ground-truth manifest, so not at load)."""
    if cfg.source.type == "manifest":
        return []
    return [
        f"stages.{name}: backend {backend!r} reads the `{column}` column of each source row, which only a "
        f"manifest source has (source.type is {cfg.source.type}): every image would fail; use a model backend, "
        "or a manifest that gives the column"
        for name, backend, column in read_columns(cfg)
    ]


def read_columns(cfg: RunConfig) -> list[tuple[str, str, str]]:
    """(stage, backend, column) of each stage that reads a column of every source row: an `input` or
    `fake` backend without a constant `options.value`; the column is its `column:` or the stage's
    default (intrinsics K, the depth stages depth, gravity g_cam)."""
    out = []
    for name, column in (
        ("intrinsics", "K"),
        ("relative_depth", "depth"),
        ("metric_depth", "depth"),
        ("gravity", "g_cam"),
    ):
        st = getattr(cfg.stages, name)
        if st is not None and st.backend in ("input", "fake") and "value" not in st.options:
            out.append((name, st.backend, st.column or column))
    return out


def source_path_problems(src) -> list[str]:
    """One line per local path of the source that is not there as the kind it must be (a folder, a
    file); URLs are the run's to read. `lift3d validate` says these without reading any data: it passed
    a missing source that `run` refuses (QA)."""
    want = {
        "folder": {"path": "folder"},
        "coco": {"annotations": "file", "images": "folder"},
        "manifest": {"path": "file", "categories": "file"},
        "index": {"path": "folder"},
    }[src.type]
    out = []
    for key, kind in want.items():
        value = getattr(src, key, None)
        if value and (problem := half_url(value)):
            out.append(f"source.{key}: {problem}")
            continue
        if not value or "://" in value:
            continue
        local = os.path.expanduser(value)
        if not os.path.exists(local):
            out.append(f"source.{key}: no such {kind} {value!r}")
        elif (kind == "folder") != os.path.isdir(local):
            out.append(f"source.{key}: {value!r} is a {'file' if kind == 'folder' else 'folder'}, not a {kind}")
    return out


def check_columns(cfg: RunConfig) -> None:
    """ConfigError listing the column_problems of cfg (`lift3d run` and `lift3d validate` refuse them)."""
    problems = column_problems(cfg)
    if problems:
        raise ConfigError("invalid config for this source:\n  " + "\n  ".join(problems))


def _unknown_options(name: str, stage: StageConfig) -> list[str]:
    """One message per `stages.<name>.options` key that the stage's backend never reads (it
    would be ignored silently: `fov: 90` for `fov_deg` gave every scene the default 60°)."""
    declared = backend_options(name, stage.backend)
    takes = f"its options: {', '.join(sorted(declared))}" if declared else "it takes no options"
    out = []
    for key in stage.options:
        if key not in declared:
            close = _closest(key, declared)
            hint = f" (did you mean {close!r}?)" if close else ""
            out.append(f"stages.{name}.options: unknown option {key!r} for backend {stage.backend}{hint}; {takes}")
    if "value" in stage.options and "value" in declared and stage.column is not None:
        # value won, and the column's per-row values were never read (QA)
        out.append(
            f"stages.{name}: options.value (one value for every image) and column {stage.column!r} (a value per "
            "row) exclude each other; keep one"
        )
    # and the values of those it reads (`fov_deg: abc` failed in the workers, `fov_deg: 0` on every image)
    return out + option_problems(name, stage.backend, stage.options)


class FusionConfig(_Strict):
    """How relative depth is calibrated to metric depth."""

    method: str = Field(default="mean_ratio", description=f"One of {METHODS}; mean_ratio is the paper's rule.")
    trim: float = Field(
        default=0.0, ge=0.0, lt=0.5, description="Fraction of worst-fitting pixels dropped, then refit."
    )

    @field_validator("method")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in METHODS:
            raise ValueError(f"unknown fusion method {v!r}; use one of {METHODS}")
        return v


class FiltersConfig(_Strict):
    """Invalid-point removal; every filter's count is written per scene."""

    near_m: float = Field(default=0.05, gt=0, description="Drop points closer than this.")
    far_m: float = Field(default=80.0, gt=0, description="Drop points farther than this.")
    edge_rtol: float | None = Field(default=0.04, gt=0, description="Depth-edge threshold; null = off.")
    edge_method: Literal["planar", "ratio"] = Field(
        default="planar", description="planar: disparity off a line (planes never edges); ratio: MoGe's 3x3 rule."
    )
    flying_rtol: float | None = Field(
        default=0.1, gt=0, description="Isolated-pixel threshold vs local median; null = off."
    )
    voxel_m: float | None = Field(default=None, gt=0, description="Voxel downsampling edge in metres; null = off.")
    outlier_std_ratio: float | None = Field(default=None, gt=0, description="Statistical outliers (k=16); null = off.")
    min_points: int = Field(
        default=1,
        ge=1,
        description="Record an image as failed when its scene keeps fewer points than this after every filter "
        "(a photo of sky, a blank wall beyond far_m); 1 commits any scene with a point.",
    )
    normal_smooth_px: int = Field(
        default=0,
        ge=0,
        le=16,
        description="Take normals on the depth averaged (as disparity: planes stay exact) over this radius "
        "where the whole window is kept; for sensor depth quantised to millimetres (RGB-D), whose 1-pixel "
        "normals are noise: 3 (configs/rgbd.yaml). 0 = the depth as it is (model depth).",
    )

    @model_validator(mode="after")
    def _range(self) -> FiltersConfig:
        if self.far_m <= self.near_m:
            raise ValueError(f"filters.far_m ({self.far_m}) must be larger than filters.near_m ({self.near_m})")
        return self


class DecodeConfig(_Strict):
    """Limits applied when images are decoded (memory safety)."""

    max_pixels: int = Field(
        default=100_000_000, ge=4, description="Refuse images above this many pixels, by header, before decoding."
    )
    resize_above_pixels: int | None = Field(
        default=16_000_000,
        ge=4,
        description="Downscale larger images to this many pixels (K, depth inputs follow); null = never.",
    )


DASHBOARD_ADDRESS_HINT = (
    "`lift3d run` joins a cluster by its GCS address (HEAD:6379); an http:// address is "
    "the dashboard's, which `lift3d submit CONFIG --address` takes"
)
RAY_CLIENT_HINT = (
    "Ray Client (ray://) cannot run a lift3d run: Ray Data's executor needs the driver's core worker, which a "
    "Ray Client driver has not (it ended as an internal AttributeError, QA). Run `lift3d run --address HEAD:6379` "
    "on a node of the cluster, or `lift3d submit CONFIG --address http://HEAD:8265` from here"
)


def address_problem(address: str | None) -> str | None:
    """Why `lift3d run` cannot join a cluster at this address (a dashboard's, a Ray Client's), or None."""
    text = (address or "").strip().lower()
    if text.startswith(("http://", "https://")):
        return DASHBOARD_ADDRESS_HINT
    if text.startswith("ray://"):
        return RAY_CLIENT_HINT
    return None


class RayConfig(_Strict):
    """How Ray is reached and sized, and when the driver gives up. Not part of the config hash."""

    stall_timeout_s: float = Field(
        default=1800.0, gt=0, description="Fail the run when no image finishes for this long, instead of hanging."
    )
    max_error_streak: int = Field(
        default=1000,
        ge=0,
        description=(
            "Stop the run when this many images fail unexpectedly (an exception no rule foresaw, or a worker "
            "that kept dying) with none lifted in between: a bug, a broken model or GPU, a full disk. An "
            "image's own fault (missing or corrupt file, no valid depth) never counts. 0 = never stop."
        ),
    )
    restart_worker_after: int = Field(
        default=3,
        ge=0,
        description=(
            "A model worker whose every image failed unexpectedly in this many batches in a row (8 images at "
            "least) exits, so Ray starts it afresh (a GPU left in an error state recovers in a new process) "
            "and retries its last batch there; one whose retry fails too restarts no more. 0 = never."
        ),
    )

    storage_retry_s: float = Field(
        default=300.0,
        ge=0,
        description=(
            "Retry an object-store call this long, in all, while the store is unreachable or busy (connection "
            "refused or reset, timeouts, 503 SlowDown), with backoff up to 30 s, before the run ends (it resumes "
            "where it stopped). Missing files and refused credentials are never retried. 0 = no retries. Must be "
            "below stall_timeout_s (the default becomes half of stall_timeout_s when that is 300 s or less)."
        ),
    )

    address: str | None = Field(default=None, description="Cluster address; null = RAY_ADDRESS or a new local Ray.")
    num_cpus: int | None = Field(default=None, ge=1, description="CPUs of a local Ray (default: all).")
    rows_per_block: int = Field(
        default=16,
        ge=1,
        description=(
            "Images per read block / write task. A task holds its block's decoded images and depth maps "
            "(~13 bytes per pixel each; ~200 MiB for a 16 MP photo): lower it for multi-megapixel images. "
            "Larger blocks amortise Ray Data's 0.1-0.2 s between two tasks on a CPU: 32 raised the steady "
            "rate ~25 % over 16 on 640x480 images on 2 cores (docs/benchmarks.md)."
        ),
    )

    heap_keep_mib: int = Field(
        default=1024,
        ge=0,
        le=2047,
        description=(
            "Arrays up to this many MiB come from, and go back to, each worker's heap (glibc's mmap and trim "
            "thresholds) instead of fresh mappings: on 12-16 MP photos every array of the lift was page-faulted in "
            "again for each image, and the lift took 1.4-2.4x the CPU (docs/benchmarks.md). A worker "
            "then holds its peak memory between images. 0 = the C library's defaults; no effect off glibc."
        ),
    )

    @field_validator("address")
    @classmethod
    def _not_a_dashboard(cls, v: str | None) -> str | None:
        if problem := address_problem(v):
            raise ValueError(f"{v}: {problem}")
        return v

    @model_validator(mode="after")
    def _retry_within_stall(self) -> RayConfig:
        if self.storage_retry_s < self.stall_timeout_s:
            return self
        if "storage_retry_s" not in self.model_fields_set:  # the default, under a shorter stall_timeout_s
            object.__setattr__(self, "storage_retry_s", self.stall_timeout_s / 2)
        else:
            raise ValueError(
                f"ray.storage_retry_s ({self.storage_retry_s:g}) must be below ray.stall_timeout_s "
                f"({self.stall_timeout_s:g}): a run waiting for its object store would be called stalled first"
            )
        return self


class RunConfig(_Strict):
    """A lift3d run: where images come from, which stages run, where scenes go."""

    source: Source
    stages: Stages = Field(default_factory=Stages)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    filters: FiltersConfig = Field(default_factory=FiltersConfig)
    decode: DecodeConfig = Field(default_factory=DecodeConfig)
    output: str = Field(description="Output root: local path or fsspec URL (s3://bucket/prefix).")
    storage_options: dict[str, Any] = Field(default_factory=dict, description="fsspec options (e.g. endpoint_url).")
    ray: RayConfig = Field(default_factory=RayConfig)
    limit: int | None = Field(
        default=None,
        ge=1,
        description="Lift at most this many more images in a run (those the root has not committed yet): "
        "each rerun with it lifts that many more; a run without it lifts the rest.",
    )

    @field_validator("output")
    @classmethod
    def _normal_output(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("is empty: give a local folder or an fsspec URL (s3://bucket/prefix)")
        if problem := half_url(value):  # `s3:/out/x` wrote to the local folder `s3:` (QA)
            raise ValueError(problem)
        return normal_url(value)  # one spelling for open_root, the folder source's check, submit's notes

    @field_validator("storage_options", mode="before")
    @classmethod
    def _no_options(cls, value):
        return {} if value is None else value  # `storage_options:` with nothing under it (YAML null)

    @model_validator(mode="after")
    def _cross_field(self) -> RunConfig:
        s = self.stages
        if s.metric_depth is None:
            raise ValueError(
                "stages.metric_depth is required: depth needs a metric scale (a metric model, or "
                "`{backend: input, column: depth}` for sensor depth)"
            )
        if s.intrinsics is None:
            raise ValueError("stages.intrinsics is required: use `{backend: default_fov}` for an explicit FoV prior")
        if s.relative_depth is not None:
            kind = relative_kind(s.relative_depth)
            if kind is not None:
                if kind not in RELATIVE_KINDS:
                    raise ValueError(f"stages.relative_depth.kind: unknown kind {kind!r}; use one of {RELATIVE_KINDS}")
                if self.fusion.method not in METHODS_FOR_KIND[kind]:
                    raise ValueError(
                        f"fusion.method {self.fusion.method!r} cannot calibrate {kind} "
                        f"(treating disparity as depth is a bug); set fusion.method to "
                        f"{DEFAULT_METHOD_FOR_KIND[kind]!r}"
                    )
        seen_groups: dict[str, str] = {}
        previous = None
        for name in BACKENDS:
            st = getattr(s, name)
            if st is None:
                continue
            if st.actor_group is not None:
                if st.backend in WEIGHTLESS_BACKENDS.get(name, ()):
                    raise ValueError(
                        f"stages.{name}.actor_group: only model backends share actors ({st.backend!r} is none)"
                    )
                if st.actor_group in seen_groups and previous != st.actor_group:
                    raise ValueError(
                        f"stages.{name}.actor_group {st.actor_group!r}: the stages of a group must be consecutive "
                        f"(stages.{seen_groups[st.actor_group]} is in it, with another stage between)"
                    )
                seen_groups.setdefault(st.actor_group, name)
            previous = st.actor_group
        for name in BACKENDS:
            st = getattr(s, name)
            constant = name in ("intrinsics", "gravity") and "value" in st.options if st is not None else False
            if st is not None and st.backend == "input" and not st.column and not constant and name != "intrinsics":
                raise ValueError(f"stages.{name}: the input backend needs `column:` naming the source column")
        return self

    def resource_problems(self, cpus: float, gpus: float) -> list[str]:
        """What this config asks of a machine with `cpus` and `gpus` that it cannot get."""
        problems, need_gpu, need_cpu = [], 0.0, 0.0
        groups_seen: set[str] = set()
        for name in BACKENDS:
            st = getattr(self.stages, name)
            if st is None or st.backend in TASK_BACKENDS:
                continue
            if st.actor_group is not None:  # one actor per group: the first stage's resources
                if st.actor_group in groups_seen:
                    continue
                groups_seen.add(st.actor_group)
            r = st.resources
            need_gpu += r.num_gpus * r.concurrency
            need_cpu += r.num_cpus * r.concurrency
            if r.num_gpus > gpus:
                problems.append(
                    f"stages.{name}.resources.num_gpus={r.num_gpus} but {gpus:g} GPU(s) are available "
                    "(set it to 0 to run this stage on the CPU)"
                )
        if need_gpu > gpus and not problems:
            problems.append(
                f"the model stages' actor pools need {need_gpu:g} GPUs together (num_gpus x concurrency) "
                f"but {gpus:g} are available: lower concurrency or num_gpus"
            )
        if need_cpu >= cpus:
            problems.append(
                f"the model stages' actors reserve {need_cpu:g} CPUs of {cpus:g}: nothing is left for decoding, "
                "lifting and writing; lower resources.num_cpus or concurrency"
            )
        elif cpus - need_cpu < 1:  # the decode/lift/write tasks take 1 CPU each: none would ever start (QA: a hang)
            problems.append(
                f"the model stages' actors reserve {need_cpu:g} CPUs of {cpus:g}: the {cpus - need_cpu:g} left "
                "cannot run a decoding, lifting or writing task, which needs 1 CPU; lower resources.num_cpus or "
                "concurrency"
            )
        return problems

    def model_stage_names(self) -> list[str]:
        return [n for n in BACKENDS if getattr(self.stages, n) is not None]


def relative_kind(stage: StageConfig) -> str | None:
    """The relative depth kind a stage produces, when known at load time."""
    if stage.kind:
        return stage.kind
    if stage.backend == "fake":
        return stage.options.get("kind", "scale_invariant_depth")
    model = (stage.model or "").lower()
    if stage.backend == "hf" and "depth-anything" in model and "metric" not in model:
        return "affine_invariant_disparity"  # Depth Anything's relative heads predict inverse depth
    if stage.backend == "moge" and "moge-2" not in model:
        return "scale_invariant_depth"  # MoGe v1
    return None


# ---------------------------------------------------------------- loading
def _closest(key: str, choices) -> str | None:
    """The choice a misspelled key most likely meant, if any is close enough."""
    close = difflib.get_close_matches(key, sorted(choices), n=1)
    return close[0] if close else None


_SOURCE_TAGS = ("folder", "coco", "manifest", "index")


def _field_path(loc: tuple) -> tuple[str, ...]:
    """A pydantic error location as the config's dotted path (without the source union's tags)."""
    return tuple(str(p) for p in loc if not (isinstance(p, str) and p in _SOURCE_TAGS))


def _format_error(
    err: ValidationError, raw: dict, overrides: tuple[_Override, ...] = (), original: dict | None = None
) -> str:
    """The lines of a config's validation errors. raw: the config validated (overrides applied);
    original: the config before them."""
    lines = []
    for e in err.errors():
        path = _field_path(e["loc"])
        loc = ".".join(path)
        if e["type"] == "extra_forbidden":
            key = str(e["loc"][-1])
            parent_model = _model_at(raw, e["loc"][:-1])
            hint = ""
            if parent_model is not None:
                close = _closest(key, parent_model.model_fields)
                hint = f" — did you mean {close!r}?" if close else f" — allowed: {', '.join(parent_model.model_fields)}"
            line = f"  {loc}: unknown key{hint}"
        elif e["type"] == "union_tag_not_found":  # a source without `type:`
            line = f"  {loc}: needs `type:` — one of folder, coco, manifest, index"
        else:
            msg = e["msg"].removeprefix("Value error, ")
            shown = e["type"] == "missing" or isinstance(e["input"], dict) or repr(e["input"]) in msg
            got = "" if shown else f" (got {e['input']!r})"
            # A model validator's message that names its own field needs no location before it; the
            # whole config's validators name theirs ("<top>: stages.intrinsics is required", QA).
            line = f"  {msg}{got}" if not loc or msg.startswith(f"{loc}.") else f"  {loc}: {msg}{got}"
        source = next((o for o in reversed(overrides) if path[: len(o.parts)] == o.parts), None)
        if e["type"] == "missing" and len(path) == 3 and path[0] == "stages" and path[2] == "backend":
            inside = next((o for o in overrides if o.parts[:2] == path[:2]), None)
            stages = original.get("stages") if isinstance(original, dict) else None
            was_off = isinstance(stages, dict) and stages.get(path[1]) is None
        else:
            inside = was_off = None
        if inside and was_off:
            # `--set stages.relative_depth.batch_size=4` on a stage the config has off (null) made it a stage
            # without a backend: "stages.relative_depth.backend: Field required" alone (QA)
            line = (
                f"  {loc}: Field required: stages.{path[1]} is off (null) in the config, so --set {inside.item} "
                f"makes it a stage without a backend; add --set stages.{path[1]}.backend=NAME to turn it on"
            )
        lines.append(line + (f" (from --set {source.item})" if source else ""))
    return "invalid config:\n" + "\n".join(lines)


def _model_at(raw: dict, loc: tuple) -> type[BaseModel] | None:
    """The pydantic model class that validates the mapping at `loc` (for key suggestions)."""
    model: type[BaseModel] = RunConfig
    node: Any = raw
    for part in loc:
        if isinstance(part, int) or part in ("folder", "coco", "manifest", "index"):
            continue
        field = model.model_fields.get(str(part))
        node = node.get(part, {}) if isinstance(node, dict) else {}
        if field is None:
            return None
        ann = field.annotation
        if part == "source":
            kind = node.get("type", "folder") if isinstance(node, dict) else "folder"
            model = {"folder": FolderSource, "coco": CocoSource, "manifest": ManifestSource, "index": IndexSource}.get(
                kind, FolderSource
            )
            continue
        candidates = [a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)]
        if not candidates:
            return None
        model = candidates[0]
    return model


@dataclass(frozen=True)
class _Override:
    """One `--set KEY=VALUE`: the path it writes, its text and the value that text stands for."""

    item: str  # as given, for messages
    parts: tuple[str, ...]  # KEY split at the dots
    text: str  # VALUE as written
    value: Any  # VALUE read as YAML, or the text itself where YAML would lose some of it
    scalar: bool  # YAML read the value as other than its text: the text is tried where the field rejects it


_YAML_COMMENT = re.compile(r"(^|\s)#")


def _parse_override(item: str) -> _Override:
    """Read one `--set KEY=VALUE`. VALUE is YAML (numbers, true/false, null, [lists], {maps}),
    except where YAML would drop text: a ` #` (YAML's comment) is kept as part of a string, and
    text that is not valid YAML (`@home`, `a: b: c`) or starts as YAML's anchors, aliases and tags do
    (`&`, `*`, `!`) is the string as written."""
    if "=" not in item:
        raise ConfigError(f"--set expects KEY=VALUE (e.g. stages.metric_depth.batch_size=8), got {item!r}")
    key, text = item.split("=", 1)
    parts = tuple(p for p in key.strip().split(".") if p)
    if not parts:
        raise ConfigError(f"--set: empty key in {item!r}")
    if text.lstrip().startswith(("&", "*", "!")):  # YAML's anchors, aliases and tags: `&a x` read as `x` (QA)
        return _Override(item, parts, text, text, scalar=False)
    try:
        value = yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as e:
        if text.lstrip().startswith(("[", "{")):  # meant as a list or mapping: say what is wrong with it
            why = " ".join(str(e).split())
            raise ConfigError(f"--set {key.strip()}: the value {text!r} is not valid YAML ({why})") from None
        return _Override(item, parts, text, text, scalar=False)
    if _YAML_COMMENT.search(text) and json.dumps(value, default=str).count("#") < text.count("#"):
        # YAML read ` #...` as a comment and dropped it; `out/run #2` is a name, never a comment.
        if isinstance(value, (list, dict)):
            raise ConfigError(
                f"--set {key.strip()}: ' #' starts a YAML comment, which would drop part of {text!r}; "
                "remove the comment or quote the text that holds the '#'"
            )
        return _Override(item, parts, text, text, scalar=False)
    # Anything YAML read as other than the text itself (a number, a bool, a date, or a mapping
    # from `out/exp: v2`) is retried as the text where its field rejects it; not a list or mapping
    # spelled as one (`[]`, `{...}`): retried as text, `source.extensions=[]` was reported as "should be
    # a valid list (got '[]')" instead of what is wrong with the list.
    bracketed = isinstance(value, (list, dict)) and text.lstrip().startswith(("[", "{"))
    scalar = value is not None and not bracketed and not (isinstance(value, str) and value == text.strip())
    return _Override(item, parts, text, value, scalar)


def _apply(raw: dict, overrides: list[_Override], literal: set[int]) -> dict:
    """Write the overrides into `raw`; those numbered in `literal` as their text."""
    for i, o in enumerate(overrides):
        node = raw
        for p in o.parts[:-1]:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        node[o.parts[-1]] = o.text if i in literal else o.value
    return raw


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Apply `a.b.c=value` overrides to a raw config mapping, each value read as `_parse_override`
    says (load_config also retries a number or bool as its text where the field wants a string)."""
    return _apply(raw, [_parse_override(o) for o in overrides], set())


def _validate(raw: dict, overrides: list[_Override]) -> RunConfig:
    """RunConfig of `raw` with the overrides; an override whose YAML reading is a number, bool or
    date that its field rejects (`output=2024`, `source.path=no`: strings) is retried as its text."""
    literal: set[int] = set()
    while True:
        data = _apply(copy.deepcopy(raw), overrides, literal)
        try:
            return RunConfig.model_validate(data)
        except ValidationError as e:
            failed = [_field_path(err["loc"]) for err in e.errors()]
            retry = {
                i
                for i, o in enumerate(overrides)
                if o.scalar and i not in literal and any(path[: len(o.parts)] == o.parts for path in failed)
            }
            if not retry:
                raise ConfigError(_format_error(e, data, tuple(overrides), raw)) from None
            literal |= retry


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load that refuses a key given twice in one mapping: YAML keeps the last one silently
    (`filters: {near_m: 0.5}` then `filters: {far_m: 3}` lost the first block)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} appears twice (first on line {seen[key] + 1})", key_node.start_mark
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


# YAML 1.1 (PyYAML) reads `1e9` and `1.5e-3` as text: its floats need a dot and a signed exponent
# (`1.5e-3` passes, `1e9` does not), so `blur_px: 1e9` failed as "must be a number, got '1e9'".
# YAML 1.2 reads them as numbers, as JSON and Python do; so does this loader.
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def load_config(
    source: str | Path | dict, overrides: list[str] | None = None, check_model_paths: bool = True
) -> RunConfig:
    """Load and validate a run config from a YAML path (or an already-parsed mapping).

    check_model_paths: refuse a `stages.*.model` spelled as a local path, or a path-valued option
    (`hub_dir`, a GeoCalib `weights` path), that is not here. Off for
    commands that only read a run's outputs (`status`, `report`, `export` of a config): the weights
    need to be where the run runs, not where its outputs are looked at."""
    if isinstance(source, dict):
        raw = json.loads(json.dumps(source))
    else:
        path = Path(source)
        if path.is_dir():
            yamls = sorted(p.name for p in path.glob("*.y*ml"))[:6]
            which = f"one of its YAML files: {', '.join(yamls)}" if yamls else "a config file (YAML)"
            raise ConfigError(f"{path} is a folder, not a config file; give {which}")
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        try:
            raw = yaml.load(path.read_text(encoding="utf-8"), Loader=_UniqueKeyLoader) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"{path}: not a text (UTF-8) YAML file: {e}") from None
        except OSError as e:
            raise ConfigError(f"{path}: cannot read the config ({e.strerror or e})") from None
    if not isinstance(raw, dict):
        raise ConfigError("a config must be a YAML mapping (source:, stages:, output:, ...)")
    cfg = _validate(raw, [_parse_override(o) for o in overrides or []])
    # Checked here, not in the models: RunConfig of a root's run.json (`lift3d status ROOT`) must
    # not depend on the machine that reads it. A run's driver loads its config (a job submitted to
    # a cluster loads it on the cluster), so the weights must be where the run starts.
    missing = [
        line
        for name in BACKENDS
        if check_model_paths and (st := getattr(cfg.stages, name)) is not None
        for line in missing_local_paths(name, st)
    ]
    if check_model_paths and not missing:
        missing += local_checkpoint_problems(cfg)
    if missing:
        raise ConfigError("invalid config:\n  " + "\n  ".join(missing))
    return cfg


def local_checkpoint_problems(cfg: RunConfig) -> list[str]:
    """What a local hf checkpoint folder's config.json says about the stage it serves, by the hf
    backends' own rules (checkpoint_problem: a SAM folder as metric_depth, relative Depth Anything as
    metric depth, a depth model as box_masks), and the fusion method against the relative kind it
    predicts, which relative_kind could not tell from a folder's name (`models/da_rel` passed with a
    depth method, and every image then failed; QA). Read where the run starts, as the model paths are."""
    from operators.backends import hf, sam

    out = []
    for name in ("intrinsics", "relative_depth", "metric_depth", "box_masks"):
        st = getattr(cfg.stages, name)
        conf = _local_hf_config(st) if st is not None and st.backend == "hf" else None
        if conf is None:
            continue
        if name == "box_masks":
            problem = sam.checkpoint_problem(st.model, conf)
        else:
            problem = hf.checkpoint_problem(name, st.model, conf, st.kind)
        if problem:
            out.append(f"stages.{name}.model: {problem.removeprefix(f'{name}: ')}")
        elif name == "relative_depth":
            kind = "scale_invariant_depth" if hf.is_metric_checkpoint(conf) else "affine_invariant_disparity"
            if cfg.fusion.method not in METHODS_FOR_KIND[kind]:
                out.append(
                    f"fusion.method {cfg.fusion.method!r} cannot calibrate {kind}, which the local model "
                    f"{st.model!r} predicts (its config.json); set fusion.method to {DEFAULT_METHOD_FOR_KIND[kind]!r}"
                )
    return out


def _local_hf_config(stage: StageConfig) -> dict | None:
    """The config.json of a stage's local checkpoint folder, when it has a readable one with a model_type."""
    if not stage.model or not spelled_as_path(stage.model) or "://" in stage.model:
        return None
    try:
        with open(os.path.join(os.path.expanduser(stage.model), "config.json"), encoding="utf-8") as f:
            conf = json.load(f)
    except (OSError, ValueError):
        return None  # the backend says what is wrong with the folder when it loads
    return conf if isinstance(conf, dict) and conf.get("model_type") else None


_NOT_HASHED_STAGE_FIELDS = {"batch_size", "resources", "runtime_env", "max_batch_pixels", "actor_group"}

SOURCE_PATH_FIELDS = ("path", "annotations", "images", "categories")
"""The `source:` fields that name files or folders."""


OBJECT_STORES = ("s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "memory")
"""Protocols whose keys have no empty segments: `s3://bucket//out` names bucket/out."""


def normal_url(text: str) -> str:
    """An object-store URL as its store names it: `S3://` is s3 (fsspec knows only lower-case
    protocols), and `s3://bucket//out` is bucket/out — stores list keys without the empty segment,
    so a root spelled with it never found its own commits (each resume re-planned the whole source,
    `status` said 0 done). Anything else (a local path, file://, http, a query string, a chained
    `a::b` URL) is returned as written."""
    if "://" not in text or "::" in text:
        return text
    scheme, rest = text.split("://", 1)
    if scheme.lower() not in OBJECT_STORES:
        return text
    path, q, query = rest.partition("?")
    return f"{scheme.lower()}://{path[:1]}{re.sub(r'/{2,}', '/', path[1:])}{q}{query}"


_HALF_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):(/?)(?!/)")


def half_url(text: str) -> str | None:
    """Why `s3:/bucket/x` or `s3:bucket/x` is refused (an object-store or http scheme without its `//`),
    or None: read as a local path, it wrote a folder `s3:` in the working directory while the user
    took the output for the bucket's (QA)."""
    m = _HALF_URL.match(text.strip())
    if not m or m.group(1).lower() not in (*OBJECT_STORES, "http", "https"):
        return None
    rest = text.strip()[m.end() :]
    return f"{text!r} is not a URL (no // after '{m.group(1)}:'): did you mean '{m.group(1)}://{rest}'?"


def absolute_path(path: str | None) -> str | None:
    """A local path as the sources read it: `~` expanded, relative to the working directory, made
    absolute and normalised. URLs (s3://...) and empty values are returned unchanged."""
    if not path or "://" in path:
        return path
    return os.path.abspath(os.path.expanduser(path))


WEIGHT_SUFFIXES = (".onnx", ".pt", ".pth", ".safetensors", ".ckpt", ".bin")
"""File name endings that make a `stages.*.model` a local file (`model.onnx`, `weights/last.ckpt`)."""


def spelled_as_path(model: str | None) -> bool:
    """Whether a `stages.*.model` is written as a local path: starting `./`, `../`, `~` or `/`, or
    ending in a weights-file suffix. URLs (`://`), hub ids (`org/name`) and bare names
    (`metric3d_vit_small`, `pinhole`) are not."""
    if not model or "://" in model:
        return False
    return model.startswith(("./", "../", "~", "/")) or model.lower().endswith(WEIGHT_SUFFIXES)


def missing_local_model(model: str | None) -> bool:
    """A model spelled as a local path that does not exist here (relative to the working directory)."""
    return spelled_as_path(model) and not os.path.exists(os.path.expanduser(model))


FOLDER_BACKENDS = ("hf",)
"""Backends whose local `model` is a transformers checkpoint folder (save_pretrained)."""

FOLDER_OPTIONS = ("hub_dir",)
"""`options:` names whose value is always a local folder (a clone for torch.hub's source="local")."""
WEIGHTS_OPTIONS = ("weights",)
"""`options:` names read like `model`: a local path when spelled as one, else a version name
(GeoCalib's `weights: pinhole | distorted | path/to/checkpoint`)."""


def _local_option(key: str, value) -> bool:
    if not isinstance(value, str) or not value or "://" in value:
        return False
    return key in FOLDER_OPTIONS or (key in WEIGHTS_OPTIONS and spelled_as_path(value))


def missing_local_paths(name: str, stage: StageConfig) -> list[str]:
    """One line per local path of a stage (its `model`, path-valued `options:`) that is not here, or (a
    `model`) not of the kind its backend loads: a folder for hf (SAM too), a file for onnx."""
    out = []
    if missing_local_model(stage.model):
        out.append(
            f"stages.{name}.model: no such file or folder {stage.model!r} (a local path; a hub id looks like org/name)"
        )
    elif stage.model and spelled_as_path(stage.model) and "://" not in stage.model:
        # The model actor said "folder does not exist" of a file, "file not found" of a folder (QA)
        local = os.path.expanduser(stage.model)
        if stage.backend in FOLDER_BACKENDS and not os.path.isdir(local):
            onnx = " (an .onnx file: backend onnx)" if local.endswith(".onnx") else ""
            out.append(
                f"stages.{name}.model: {stage.model!r} is a file; backend {stage.backend} loads a folder saved with "
                f"save_pretrained (config.json + weights){onnx}"
            )
        elif stage.backend == "onnx" and not os.path.isfile(local):
            out.append(f"stages.{name}.model: {stage.model!r} is a folder; backend onnx loads an exported .onnx file")
    for key, value in stage.options.items():
        if _local_option(key, value) and not os.path.exists(os.path.expanduser(value)):
            out.append(f"stages.{name}.options.{key}: no such file or folder {value!r} (a local path)")
    return out


def absolute_stage_paths(stage: dict, options: bool = True) -> dict:
    """A stage's dumped config with its local paths absolute (`model`, and path-valued `options:`
    unless options=False), as config_hash hashes them and `lift3d submit` ships them. Changes
    `stage` in place; returns it."""
    if stage.get("model"):
        stage["model"] = model_path(stage["model"])
    opts = (stage.get("options") or {}) if options else {}
    for key, value in opts.items():
        if _local_option(key, value):
            opts[key] = absolute_path(value)
    return stage


def model_path(model: str | None) -> str | None:
    """`stages.*.model` made absolute when it names a local file or folder: one spelled as a path
    (spelled_as_path), or a `dir/name` that exists relative to the working directory (as
    `from_pretrained` would find it before trying the hub). Hub ids that are not here, URLs and
    bare names (`metric3d_vit_small`, a GeoCalib or PerspectiveFields version) are kept."""
    if not model or "://" in model:
        return model
    if spelled_as_path(model) or ("/" in model and os.path.exists(model)):
        return absolute_path(model)
    return model


def with_absolute_paths(cfg: RunConfig) -> RunConfig:
    """The config with every local path absolute: source paths, a stage's local paths
    (absolute_stage_paths) and the output; URLs and hub ids untouched. These are the paths
    config_hash hashes, so the hash is unchanged. Ray workers do not share the driver's working
    directory (on a cluster started elsewhere, or a submitted job's working_dir), so `lift3d run`
    and `lift3d submit` both hand the workers this."""
    data = _absolute_paths(cfg.model_dump(mode="json"))
    data["output"] = absolute_path(data["output"])
    return RunConfig.model_validate(data)


def _absolute_paths(data: dict, sources: bool = True, stages: bool = True, options: bool = True) -> dict:
    """A dumped config's local source paths and stage paths (absolute_stage_paths) made absolute,
    in place; the flags leave a kind as written (config_hash's rules for older roots)."""
    if sources:
        for key in SOURCE_PATH_FIELDS:
            if key in data["source"]:
                data["source"][key] = absolute_path(data["source"][key])
    if stages:
        for stage in data["stages"].values():
            if isinstance(stage, dict):
                absolute_stage_paths(stage, options=options)
    return data


def config_hash(
    cfg: RunConfig, paths_as_spelled: bool = False, models_as_spelled: bool = False, options_as_spelled: bool = False
) -> str:
    """A stable hash of everything that changes the outputs.

    Ray settings, batch sizes, resources, the output root and `limit` do not change any scene, so
    a resume may tune them freely. Local source paths and a stage's local paths (its model, a
    `hub_dir` or `weights` option) are hashed absolute, so `frames.jsonl` and `/data/frames.jsonl`
    (what `lift3d submit` sends the cluster) hash alike. Roots started before those rules carry
    the hash of the paths as written then: `paths_as_spelled` (no rule), `models_as_spelled`
    (source paths absolute, a stage's paths as written) and `options_as_spelled` (source and model
    paths absolute, path-valued options as written) give those.
    """
    data = hashed_part(cfg.model_dump(mode="json"))
    _absolute_paths(
        data,
        sources=not paths_as_spelled,
        stages=not (paths_as_spelled or models_as_spelled),
        options=not options_as_spelled,
    )
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


LATER_FIELDS: dict[str, object] = {"filters.min_points": 1, "filters.normal_smooth_px": 0}
"""Hashed fields added after roots were first written, by dotted key, each with the value that does
what lift3d did before the field existed. config_hash leaves such a field out while it holds that
value, so a new field changes no existing root's hash (each would otherwise refuse every root
started before it), while a run that sets it differs. Every new field that changes the outputs
goes here, with a default equal to its old behaviour: the pinned hash in tests/unit/test_config.py
fails otherwise."""


def hashed_part(data: dict) -> dict:
    """The part of a dumped config that config_hash hashes (paths as they are in `data`): without
    the Ray settings, output, storage_options, limit, each stage's batching and resources, and the
    LATER_FIELDS that hold their old behaviour."""
    data = {k: v for k, v in data.items() if k not in ("ray", "output", "storage_options", "limit")}
    for key, old in LATER_FIELDS.items():
        *parents, leaf = key.split(".")
        part = data
        for name in parents:
            part = part.get(name) if isinstance(part, dict) else None
        if isinstance(part, dict) and leaf in part and part[leaf] == old:
            data = _without(data, parents, leaf)
    stages = data.get("stages") or {}
    data["stages"] = {
        name: ({k: v for k, v in st.items() if k not in _NOT_HASHED_STAGE_FIELDS} if isinstance(st, dict) else st)
        for name, st in stages.items()
    }
    return data


def _without(data: dict, parents: list[str], leaf: str) -> dict:
    """`data` with data[p0][p1]...[leaf] left out, copying each dict on the way (not in place)."""
    if not parents:
        return {k: v for k, v in data.items() if k != leaf}
    head, *rest = parents
    return {**data, head: _without(data[head], rest, leaf)}


def config_differences(old: dict, new: dict, limit: int = 8) -> list[str]:
    """`key: old → new` for each hashed value that differs between two dumped configs (run.json's and
    this run's, paths absolute in both), dotted keys, at most `limit` of them."""

    def flat(d, prefix=""):
        out = {}
        for k, v in (d or {}).items():
            if isinstance(v, dict) and v:
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    def subtree_elsewhere(k, here, there) -> bool:
        """k is empty here ({} or null) and a subtree there, whose keys say what differs (QA: `options: {}
        → null` was printed above `options.value: null → [0, 1, 0]`)."""
        return here.get(k) in (None, {}) and any(x.startswith(f"{k}.") for x in there)

    a, b = flat(hashed_part(old)), flat(hashed_part(new))
    a, b = {**LATER_FIELDS, **a}, {**LATER_FIELDS, **b}  # a field from before it existed: its old behaviour
    keys = sorted(
        k
        for k in a.keys() | b.keys()
        if a.get(k) != b.get(k) and not subtree_elsewhere(k, a, b) and not subtree_elsewhere(k, b, a)
    )
    return [f"{k}: {json.dumps(a.get(k))} → {json.dumps(b.get(k))}" for k in keys[:limit]] + (
        [f"... and {len(keys) - limit} more"] if len(keys) > limit else []
    )
