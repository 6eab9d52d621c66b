"""Scale calibration: relative depth (fine geometry) fused with metric depth (global scale).

The relative map's kind decides which model is fitted (see docs/conventions.md):

| kind                          | model fitted                 | methods                                    |
|-------------------------------|------------------------------|--------------------------------------------|
| scale_invariant_depth         | d = s · r                    | mean_ratio (the paper's), median_ratio,    |
|                               |                              | least_squares, scale_shift                 |
| affine_invariant_depth        | d = s · r + b                | scale_shift                                |
| affine_invariant_disparity    | 1/d = s · r + b              | disparity_scale_shift                      |

Treating disparity as depth is a bug, so a method that does not fit a kind is an error, not a
silent fallback. `trim` (a fraction in [0, 0.5)) makes any method robust: fit, drop the pixels
with the largest relative residuals, refit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from operators.geometry.errors import GeometryError

RELATIVE_KINDS = ("scale_invariant_depth", "affine_invariant_depth", "affine_invariant_disparity")
METHODS_FOR_KIND = {
    "scale_invariant_depth": ("mean_ratio", "median_ratio", "least_squares", "scale_shift"),
    "affine_invariant_depth": ("scale_shift",),
    "affine_invariant_disparity": ("disparity_scale_shift",),
}
METHODS = ("mean_ratio", "median_ratio", "least_squares", "scale_shift", "disparity_scale_shift")
DEFAULT_METHOD_FOR_KIND = {
    "scale_invariant_depth": "mean_ratio",
    "affine_invariant_depth": "scale_shift",
    "affine_invariant_disparity": "disparity_scale_shift",
}
MIN_VALID_PIXELS = 16


@dataclass(frozen=True)
class Calibration:
    """A fitted calibration.

    depth_m: (H, W) float32 calibrated metric depth (0 where `valid` is False).
    valid: (H, W) bool — pixels where the calibrated depth is defined and positive.
    scale, shift: the fitted model's parameters (shift 0 for scale-only methods); in disparity
    space for `disparity_scale_shift`.
    abs_rel: mean |d_cal − d_metric| / d_metric over the fit pixels (the quality figure).
    n_fit: pixels used by the final fit.
    """

    depth_m: np.ndarray
    valid: np.ndarray
    scale: float
    shift: float
    method: str
    kind: str
    abs_rel: float
    n_fit: int

    def record(self) -> dict:
        """The JSON-able summary written with every scene."""
        return {
            "method": self.method,
            "kind": self.kind,
            "scale": self.scale,
            "shift": self.shift,
            "abs_rel_vs_metric": self.abs_rel,
            "n_fit_pixels": self.n_fit,
        }


def check_method(kind: str, method: str) -> None:
    """Raise GeometryError when `method` cannot calibrate relative maps of `kind`."""
    if kind not in METHODS_FOR_KIND:
        raise GeometryError(f"unknown relative depth kind {kind!r}; expected one of {RELATIVE_KINDS}")
    if method not in METHODS_FOR_KIND[kind]:
        raise GeometryError(
            f"calibration method {method!r} does not fit relative depth of kind {kind!r}; "
            f"use one of {METHODS_FOR_KIND[kind]}"
        )


def _fit(method: str, r: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    """Fit the method's model on 1-D float64 arrays (relative r, metric m). Returns (scale, shift)."""
    if method == "mean_ratio":
        return float(m.mean() / r.mean()), 0.0
    if method == "median_ratio":
        return float(np.median(m / r)), 0.0
    if method == "least_squares":
        return float(np.dot(r, m) / np.dot(r, r)), 0.0
    target = 1.0 / m if method == "disparity_scale_shift" else m
    r_mean, t_mean = r.mean(), target.mean()
    var = np.mean((r - r_mean) ** 2)
    if not var > 1e-12 * max(r_mean**2, 1e-30):
        raise GeometryError("relative depth is constant over the valid pixels: scale and shift are undetermined")
    scale = float(np.mean((r - r_mean) * (target - t_mean)) / var)
    return scale, float(t_mean - scale * r_mean)


def _apply(method: str, r: np.ndarray, scale: float, shift: float) -> np.ndarray:
    if method == "disparity_scale_shift":
        disp = scale * r + shift
        with np.errstate(divide="ignore"):
            return np.where(disp > 0, 1.0 / disp, 0.0)
    return scale * r + shift


def calibrate(
    depth_rel: np.ndarray,
    kind: str,
    depth_metric: np.ndarray,
    valid: np.ndarray | None = None,
    method: str | None = None,
    trim: float = 0.0,
) -> Calibration:
    """Fit relative depth to metric depth over the valid pixels and return calibrated metric depth.

    depth_rel: (H, W) relative map of `kind`; depth_metric: (H, W) metres; valid: (H, W) bool of
    pixels both maps trust (non-finite and non-positive values are always excluded). method:
    one of METHODS, default the kind's (`mean_ratio` for scale-invariant depth — the paper's
    rule s = mean(d_metric)/mean(d_rel)). trim: fraction of the worst-fitting pixels dropped
    before a refit.

    Raises GeometryError on degenerate input (fewer than 16 valid pixels, constant relative
    depth, a non-positive scale, or a disparity fit that turns most pixels negative).
    """
    method = method or DEFAULT_METHOD_FOR_KIND.get(kind, "")
    check_method(kind, method)
    if not 0.0 <= trim < 0.5:
        raise GeometryError(f"trim must be in [0, 0.5), got {trim}")
    rel = np.asarray(depth_rel, dtype=np.float32)
    met = np.asarray(depth_metric, dtype=np.float32)
    if rel.shape != met.shape or rel.ndim != 2:
        raise GeometryError(f"relative {rel.shape} and metric {met.shape} depth must be the same (H, W)")
    ok = np.isfinite(rel) & np.isfinite(met) & (met > 0)
    # Disparity may be zero (points at infinity) but depth-like relative maps must be positive.
    ok &= (rel >= 0) if kind == "affine_invariant_disparity" else (rel > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    n = int(ok.sum())
    if n < MIN_VALID_PIXELS:
        raise GeometryError(f"scale calibration needs at least {MIN_VALID_PIXELS} valid pixels, got {n}")
    r = rel[ok].astype(np.float64)
    m = met[ok].astype(np.float64)
    scale, shift = _fit(method, r, m)
    if trim > 0:
        # |log ratio| ranks an over- and an under-estimate by the same factor equally (|fit − m|/m
        # would drop more of the pixels whose metric value rose, biasing the scale).
        with np.errstate(divide="ignore", invalid="ignore"):
            resid = np.abs(np.log(np.maximum(_apply(method, r, scale, shift), 1e-12) / m))
        keep = resid <= np.quantile(resid, 1.0 - trim)
        if keep.sum() >= MIN_VALID_PIXELS:
            r, m = r[keep], m[keep]
            scale, shift = _fit(method, r, m)
    if not (np.isfinite(scale) and np.isfinite(shift)) or scale <= 0:
        raise GeometryError(f"scale calibration ({method}) gave a non-positive or non-finite scale {scale:.4g}")

    fit_depth = _apply(method, r, scale, shift)
    abs_rel = float(np.mean(np.abs(fit_depth - m) / m))
    out = np.zeros(rel.shape, dtype=np.float32)
    defined = np.isfinite(rel) & ((rel >= 0) if kind == "affine_invariant_disparity" else (rel > 0))
    out[defined] = _apply(method, rel[defined].astype(np.float64), scale, shift)
    out_valid = defined & (out > 0) & np.isfinite(out)
    if method == "disparity_scale_shift":
        lost = 1.0 - out_valid[ok].mean()
        if lost > 0.5:
            raise GeometryError(
                f"disparity fit makes {lost:.0%} of the valid pixels negative: the relative map is "
                "probably not affine-invariant disparity"
            )
    out[~out_valid] = 0.0
    return Calibration(out, out_valid, scale, shift, method, kind, abs_rel, int(r.size))
