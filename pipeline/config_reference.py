"""docs/config.md, generated from the config's own models (pipeline/config.py): every key, its
default and its description, and the `options:` each backend reads.

    python -m pipeline.config_reference > docs/config.md

tests/unit/test_config_reference.py fails when docs/config.md is not what this prints, so the
reference cannot drift from the code.
"""

from __future__ import annotations

import inspect
import json
import typing

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from operators.backends.base import TEST_BACKENDS
from operators.stages.models import backend_options
from pipeline import config as C

HEADER = """# Configuration reference

Generated from `pipeline/config.py` by `python -m pipeline.config_reference > docs/config.md`
(a test keeps the two equal). A run config is YAML; `--set KEY=VALUE` overrides any key
(README, "Configuration"). Keys not listed here are refused at load. Batch sizes, resources,
`runtime_env`, `ray`, `output`, `storage_options` and `limit` are not part of the config hash: a
resumed run may change them.
"""


def _models(annotation) -> list[type[BaseModel]]:
    """The config models an annotation holds (a model, `Model | None`, a union of models)."""
    args = typing.get_args(annotation) or (annotation,)
    out = []
    for a in args:
        out += _models(a) if typing.get_args(a) else ([a] if isinstance(a, type) and issubclass(a, BaseModel) else [])
    return out


def _default(field) -> str:
    if field.default is PydanticUndefined:
        return "required" if field.default_factory is None else _text(field.default_factory())
    return _text(field.default)


def _text(value) -> str:
    return "see below" if isinstance(value, BaseModel) else f"`{json.dumps(value)}`"


def _rows(model: type[BaseModel], prefix: str) -> list[str]:
    rows = []
    for name, field in model.model_fields.items():
        nested = _models(field.annotation)
        doc = (nested[0].__doc__ or "").strip().split("\n")[0] if nested else ""  # a section's own doc
        desc = field.description or doc or ("selects this kind of source" if name == "type" else "")
        rows.append(f"| `{prefix}{name}` | {_default(field)} | {desc.replace('|', '/')} |")
        if len(nested) == 1 and nested[0] not in (C.StageConfig,):
            rows += _rows(nested[0], f"{prefix}{name}.")
    return rows


def _table(rows: list[str]) -> list[str]:
    return ["| key | default | meaning |", "|---|---|---|", *rows, ""]


def reference() -> str:
    out = [HEADER]
    out += ["## source", "", "One of the source types, chosen by `type`.", ""]
    for model in _models(C.RunConfig.model_fields["source"].annotation):
        kind = model.model_fields["type"].default
        out += [f"### `type: {kind}`", "", inspect.cleandoc(model.__doc__ or ""), ""]
        out += _table(_rows(model, "source."))
    out += ["## stages", "", inspect.cleandoc(C.Stages.__doc__ or ""), ""]
    out += _table([f"| `stages.{n}` | {_default(f)} | {f.description} |" for n, f in C.Stages.model_fields.items()])
    out += ["Each stage (`stages.NAME`):", ""]
    out += _table(_rows(C.StageConfig, "stages.NAME."))
    out += ["### backends and their `options:`", ""]
    out += ["| stage | backend | options |", "|---|---|---|"]
    for stage, names in C.BACKENDS.items():
        for backend in names:
            if backend in TEST_BACKENDS:
                continue
            opts = sorted(backend_options(stage, backend))
            out.append(f"| {stage} | `{backend}` | {', '.join(f'`{o}`' for o in opts) or '—'} |")
    out.append("")
    for name in ("fusion", "filters", "decode", "ray"):
        model = _models(C.RunConfig.model_fields[name].annotation)[0]
        out += [f"## {name}", "", inspect.cleandoc(model.__doc__ or ""), ""]
        out += _table(_rows(model, f"{name}."))
    out += ["## the rest", ""]
    out += _table(
        [
            f"| `{n}` | {_default(f)} | {f.description or ''} |"
            for n, f in C.RunConfig.model_fields.items()
            if n in ("output", "storage_options", "limit")
        ]
    )
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":
    print(reference(), end="")
