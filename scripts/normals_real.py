"""How far the lifted grid normals of real RGB-D frames are from their scenes' planes.

Real frames have no ground-truth normals, but their floors, walls and table tops are planes: for
every frame of ../shared/data's rgbd_manifest.json (sensor depth; KITTI's LiDAR left out: too sparse
for grid normals) this lifts the frame with its own depth and K (`lift_depth`, the product's path,
floor-plane gravity) once per `filters.normal_smooth_px`, finds the three largest planes of the
lifted points by RANSAC (1 cm, seeded; the same planes for every radius) and prints the angle between
each plane point's normal and its plane's: median and 90th percentile, and the share of kept points
that have a normal at all (all four neighbours kept).

    python scripts/normals_real.py                 # radii 0 and 3
    python scripts/normals_real.py --radii 0 1 2 3 5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from operators.geometry.lift import FilterConfig, lift_depth  # noqa: E402
from pipeline.rgbd_readers import load_frame, load_manifest, shared_data_root  # noqa: E402


def planes(points: np.ndarray, n_planes: int = 3, tol_m: float = 0.01, draws: int = 400, seed: int = 0) -> np.ndarray:
    """(N,) int: the plane (0…n_planes − 1) each point lies on, −1 for none (RANSAC, then a least-squares refit)."""
    rng = np.random.default_rng(seed)
    label = np.full(len(points), -1)
    for p in range(n_planes):
        free = np.flatnonzero(label < 0)
        if len(free) < 3:
            break
        best = None
        for _ in range(draws):
            a, b, c = points[rng.choice(free, 3, replace=False)]
            n = np.cross(b - a, c - a)
            if np.linalg.norm(n) < 1e-9:
                continue
            n /= np.linalg.norm(n)
            on = np.abs((points[free] - a) @ n) < tol_m
            if best is None or on.sum() > best.sum():
                best = on
        q = points[free[best]]
        centre = q.mean(0)
        n = np.linalg.eigh(np.cov((q - centre).T))[1][:, 0]  # refit: the direction of least scatter
        label[free[np.abs((points[free] - centre) @ n) < tol_m]] = p
    return label


def plane_normal(points: np.ndarray) -> np.ndarray:
    centre = points.mean(0)
    return np.linalg.eigh(np.cov((points - centre).T))[1][:, 0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--radii", type=int, nargs="+", default=[0, 3], help="filters.normal_smooth_px values")
    args = ap.parse_args()
    root = shared_data_root()
    if root is None:
        sys.exit("the shared reference data was not found (../shared/data)")
    print(f"{'frame':<40}" + "".join(f"{f'r={r}: median / p90 / with normal':>36}" for r in args.radii))
    for e in load_manifest(root):
        if float(e["depth_scale"]) == 256:  # KITTI's LiDAR
            continue
        f = load_frame(root, e["source"], e["id"])
        cells, labels = [], None
        for r in args.radii:
            res = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None, FilterConfig(normal_smooth_px=r))
            if labels is None:  # the planes of the points (the same for every radius: positions do not change)
                labels = planes(res.coord.astype(np.float64))
            ang = []
            for p in range(labels.max() + 1):
                on = labels == p
                n = plane_normal(res.coord[on].astype(np.float64))
                ang.append(np.degrees(np.arccos(np.clip(np.abs(res.normal[on] @ n), 0, 1))))
            ang = np.concatenate(ang)
            kept = res.depth_m > 0
            four = np.zeros_like(kept)
            four[1:-1, 1:-1] = kept[1:-1, 1:-1] & kept[:-2, 1:-1] & kept[2:, 1:-1] & kept[1:-1, :-2] & kept[1:-1, 2:]
            share = four.sum() / kept.sum()
            cells.append(f"{np.median(ang):>14.1f}° / {np.percentile(ang, 90):5.1f}° / {100 * share:4.0f} %")
        print(f"{e['source'] + '/' + e['id']:<40}" + "".join(f"{c:>36}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
