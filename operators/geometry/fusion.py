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

from operators.geometry import kernels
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
_KIND_CODE = {
    "scale_invariant_depth": kernels.SCALE_INVARIANT_DEPTH,
    "affine_invariant_depth": kernels.AFFINE_DEPTH,
    "affine_invariant_disparity": kernels.AFFINE_DISPARITY,
}


@dataclass(frozen=True)
class Calibration:
    """A fitted calibration.

    depth_m: (H, W) float32 calibrated metric depth (0 where `valid` is False).
    valid: (H, W) bool — pixels where the calibrated depth is defined and positive.
    scale, shift: the fitted model's parameters (shift 0 for scale-only methods); in disparity
    space for `disparity_scale_shift`.
    abs_rel: mean |d_cal − d_metric| / d_metric over the fit pixels (the quality figure).
    n_fit: pixels used by the final fit. trim: the fraction of worst-fitting pixels dropped before
    the refit (0: none).
    """

    depth_m: np.ndarray
    valid: np.ndarray
    scale: float
    shift: float
    method: str
    kind: str
    abs_rel: float
    n_fit: int
    trim: float = 0.0

    def record(self) -> dict:
        """The JSON-able summary written with every scene."""
        return {
            "method": self.method,
            "kind": self.kind,
            "scale": self.scale,
            "shift": self.shift,
            "abs_rel_vs_metric": self.abs_rel,
            "n_fit_pixels": self.n_fit,
            "trim": self.trim,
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


def _moments(r: np.ndarray, m: np.ndarray, disparity: bool) -> tuple:
    """`kernels.fit_moments`' sums, of 1-D float64 fit pixels (the trimmed refit)."""
    t = 1.0 / m if disparity else m
    dr = r - r.mean()
    return r.size, r.sum(), t.sum(), np.dot(dr, dr), np.dot(dr, t - t.mean()), np.dot(r, r), np.dot(r, m)


def _fit(method: str, moments: tuple, r: np.ndarray | None = None, m: np.ndarray | None = None) -> tuple[float, float]:
    """(scale, shift) of the method's model from the fit pixels' sums (`kernels.fit_moments`);
    median_ratio needs the pixels themselves (1-D float64 relative r, metric m)."""
    n, sr, st, cvv, cvt, srr, srm = moments
    if method == "mean_ratio":
        return float(st / sr), 0.0
    if method == "median_ratio":
        return float(np.median(m / r)), 0.0
    if method == "least_squares":
        return float(srm / srr), 0.0
    r_mean, t_mean = sr / n, st / n
    if not cvv / n > 1e-12 * max(r_mean**2, 1e-30):
        raise GeometryError("relative depth is constant over the valid pixels: scale and shift are undetermined")
    scale = float(cvt / cvv)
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
    rel_valid: np.ndarray | None = None,
) -> Calibration:
    """Fit relative depth to metric depth over the valid pixels and return calibrated metric depth.

    depth_rel: (H, W) relative map of `kind`; depth_metric: (H, W) metres; valid: (H, W) bool of
    pixels both maps trust, the fit pixels (non-finite values, metric values ≤ 0 and, for
    scale-invariant depth, relative values ≤ 0 are always excluded; with a shift to fit, a relative
    value of any sign counts). method: one of METHODS, default the kind's (`mean_ratio` for
    scale-invariant depth — the paper's rule s = mean(d_metric)/mean(d_rel)). trim: fraction of
    the worst-fitting pixels dropped before a refit. rel_valid: (H, W) bool of the pixels where
    the relative map is defined (its model's mask; default all): the calibrated depth covers those
    of them where the fitted depth is positive, metric holes included.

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
    disparity = kind == "affine_invariant_disparity"
    code = _KIND_CODE[kind]
    ok = np.ones(rel.shape, bool) if valid is None else np.ascontiguousarray(valid, dtype=bool)
    rel_ok = np.ones(rel.shape, bool) if rel_valid is None else np.ascontiguousarray(rel_valid, dtype=bool)
    if ok.shape != rel.shape or rel_ok.shape != rel.shape:
        raise GeometryError(f"valid {ok.shape}, rel_valid {rel_ok.shape} and depth {rel.shape} must be the same (H, W)")
    rel, met = np.ascontiguousarray(rel), np.ascontiguousarray(met)
    moments = kernels.fit_moments(rel, met, ok, code, method in ("scale_shift", "disparity_scale_shift"))
    n = int(moments[0])
    if n < MIN_VALID_PIXELS:
        raise GeometryError(f"scale calibration needs at least {MIN_VALID_PIXELS} valid pixels, got {n}")
    r = m = None
    if method == "median_ratio" or trim > 0:
        fit = np.empty(rel.shape, bool)
        kernels.fit_mask(rel, met, ok, code, fit)
        r, m = rel[fit].astype(np.float64), met[fit].astype(np.float64)
    scale, shift = _fit(method, moments, r, m)
    if trim > 0:
        # |log ratio| ranks an over- and an under-estimate by the same factor equally (|fit − m|/m
        # would drop more of the pixels whose metric value rose, biasing the scale).
        with np.errstate(divide="ignore", invalid="ignore"):
            resid = np.abs(np.log(np.maximum(_apply(method, r, scale, shift), 1e-12) / m))
        keep = resid <= np.quantile(resid, 1.0 - trim)
        if keep.sum() >= MIN_VALID_PIXELS:
            r, m = r[keep], m[keep]
            scale, shift = _fit(method, _moments(r, m, disparity), r, m)
    if not (np.isfinite(scale) and np.isfinite(shift)) or scale <= 0:
        raise GeometryError(f"scale calibration ({method}) gave a non-positive or non-finite scale {scale:.4g}")

    out = np.empty(rel.shape, dtype=np.float32)
    out_valid = np.empty(rel.shape, dtype=bool)
    abs_rel_sum, n_fit, n_fit_valid = kernels.apply_calibration(
        rel, met, ok, rel_ok, scale, shift, code, out, out_valid
    )
    if r is not None:  # trimmed: the quality figure over the pixels of the final fit
        fit_depth = _apply(method, r, scale, shift)
        abs_rel_sum, n_fit = float(np.sum(np.abs(fit_depth - m) / m)), r.size
    if method == "disparity_scale_shift":
        lost = 1.0 - n_fit_valid / n
        if lost > 0.5:
            raise GeometryError(
                f"disparity fit makes {lost:.0%} of the valid pixels negative: the relative map is "
                "probably not affine-invariant disparity"
            )
    return Calibration(out, out_valid, scale, shift, method, kind, float(abs_rel_sum / n_fit), int(n_fit), trim)
