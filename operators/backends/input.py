"""The `input` backend: values the source row already carries (sensor depth, known K, gravity,
predictions made elsewhere). Files named in the row arrive as bytes, fetched by the pipeline."""

from __future__ import annotations

import io

import cv2
import numpy as np

from operators.stages.base import RowError

NPY_MAGIC = b"\x93NUMPY"


def decode_depth(data: bytes, scale: float | None, what: str = "depth") -> np.ndarray:
    """Decode a depth-like map from .npy (float, metres unless `scale`) or an integer PNG/TIFF.

    scale: raw value / scale = metres (1000 for millimetre PNGs, 5000 for TUM, 256 for KITTI).
    Integer images need a scale; 0 means invalid and stays 0. Returns (H, W) float32.
    """
    if not data:
        raise RowError(f"{what}: empty file")
    scale = _scale(scale, what)
    if data[:6] == NPY_MAGIC:
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except ValueError as e:
            raise RowError(f"{what}: unreadable .npy ({e})") from None
        if arr.dtype.kind not in "biuf":
            raise RowError(f"{what}: the .npy holds {arr.dtype}, not numbers")
        arr = np.asarray(arr, dtype=np.float32)
        if scale:
            arr = arr / np.float32(scale)
    else:
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise RowError(f"{what}: not a decodable image or .npy file")
        if raw.ndim == 3:
            raise RowError(f"{what}: expected a single-channel map, got {raw.shape[2]} channels")
        if np.issubdtype(raw.dtype, np.integer):
            if not scale:
                raise RowError(f"{what}: integer map needs depth_scale (raw / scale = metres)")
            arr = raw.astype(np.float32) / np.float32(scale)
        else:
            arr = raw.astype(np.float32) / np.float32(scale or 1.0)
    if arr.ndim != 2:
        raise RowError(f"{what}: expected an (H, W) map, got shape {arr.shape}")
    return arr


def _scale(value: object, what: str) -> float | None:
    """A row's `<column>_scale` / `depth_scale` (raw / scale = metres) as a positive number; None
    for none (absent, empty, 0 or "0"). A manifest's CSV cells are text: "1000" is read, "1,000" is not."""
    if value is None or value == "":
        return None
    try:
        s = float(value) if not isinstance(value, bool) else float("nan")
    except (TypeError, ValueError):
        s = float("nan")
    if s == 0:
        return None  # 0 and "0" alike
    if not np.isfinite(s) or s <= 0:
        raise RowError(f"{what}: depth_scale must be a positive number (raw / scale = metres), got {value!r}")
    return s


def check_size(arr: np.ndarray, image: np.ndarray, what: str) -> None:
    if arr.shape[:2] != image.shape[:2]:
        raise RowError(f"{what} is {arr.shape[1]}x{arr.shape[0]} but the image is {image.shape[1]}x{image.shape[0]}")


def vector3(value: object, what: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise RowError(f"{what} must be a 3-vector, got {value!r}") from None
    if not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
        raise RowError(f"{what} must be a finite non-zero 3-vector, got {v.tolist()}")
    return v / np.linalg.norm(v)
