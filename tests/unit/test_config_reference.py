"""docs/config.md is what pipeline.config_reference prints: the reference cannot drift from the code."""

from pathlib import Path

from pipeline import config as C
from pipeline.config_reference import reference

DOC = Path(__file__).resolve().parents[2] / "docs" / "config.md"


def test_docs_config_md_is_current():
    assert DOC.read_text() == reference(), "regenerate: python -m pipeline.config_reference > docs/config.md"


def test_every_key_is_in_it():
    text = reference()
    for name in ("fusion", "filters", "decode", "ray"):
        for key in getattr(C, type(C.RunConfig.model_fields[name].default_factory()).__name__).model_fields:
            assert f"`{name}.{key}`" in text, (name, key)
    for key in C.StageConfig.model_fields:
        assert f"`stages.NAME.{key}`" in text
    assert "`source.extensions`" in text and "`type: index`" in text and "| gravity | `geocalib` |" in text
    assert "crashtest" not in text  # a test-suite backend
