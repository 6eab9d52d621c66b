"""decode.max_pixels, not Pillow's own module-wide guard, decides which images are too large."""

import io

import numpy as np
import pytest
from PIL import Image

from operators.stages.base import RowError
from operators.stages.decode import decode_image


def _png(arr) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def test_decode_limit_is_lift3ds_not_pillows(monkeypatch):
    """Pillow refuses images over its own module-wide limit (~89 MP) when it opens them; decode.max_pixels
    (100 MP by default, and settable) must be the limit that applies, above or below Pillow's."""
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # Pillow's guard, shrunk: warns over 1000, fails over 2000
    data = _png(np.zeros((50, 60, 3), np.uint8))  # 3000 pixels
    rgb, _, _ = decode_image(data, max_pixels=3000)
    assert rgb.shape == (50, 60, 3)
    with pytest.raises(RowError, match=r"50 = 3000 pixels, over the limit of 2999 \(decode.max_pixels\)"):
        decode_image(data, max_pixels=2999)
    assert Image.MAX_IMAGE_PIXELS == 1000  # put back


def test_a_tiff_is_checked_again_when_it_loads_and_still_decodes(monkeypatch):
    """Pillow's TIFF reader checks its limit a second time while loading the pixels."""
    from operators.stages.decode import DecodeStage

    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)
    buf = io.BytesIO()
    Image.fromarray(np.zeros((50, 60, 3), np.uint8)).save(buf, format="TIFF")
    out = DecodeStage(max_pixels=10_000)(
        {"image_id": np.array(["a", "b"], dtype=object), "error": np.array(["", ""], dtype=object),
         "image_bytes": np.array([_png(np.zeros((50, 60, 3), np.uint8)), buf.getvalue()], dtype=object)}
    )  # fmt: skip
    assert list(out["error"]) == ["", ""] and out["image"][1].shape == (50, 60, 3)
