"""The install commands a missing backend prints are the ones docs/install-models.md gives (QA:
the hints left out `--no-deps`, which pulls a second OpenCV in, and named a `lift3d` package that
is not on PyPI, so that whoever published one would be installed instead)."""

import re
from pathlib import Path

from operators.backends import geocalib, hf, perspective_fields, sam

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
