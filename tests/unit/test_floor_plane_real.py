"""The floor-plane gravity fallback on the real RGB-D frames of ../shared/data, under many seeds.

The same frame lifted under another image id must give the same floor: the search runs on a sample
that the lifting stage seeds from the depth map (it was the id), and its plane is refit on all points.
SUN RGB-D 000002 shows only a strip of floor past a bed and a bench (≈5 % of the points, 12 % of
the up-facing ones); before the adaptive search it was found for 6 seeds in 50 (QA: 13 of 14 ids
failed with "no floor/ground plane found").

Truth: SUN RGB-D's Rtilt gives gravity and `derived/calib_gravity.json` the camera height above
the floor measured along Rtilt's up. The depth's own floor is tilted 1.5–1.9° against that up
(the same file's `floor_normal_angle_to_up_deg`) and lies 2–4 m away, so the camera's distance to
the floor plane differs from that height by up to 10 cm (000002). The floor plane of the folder's
own check — a least-squares fit to the points within ±5 cm of that height — is the tight reference.
Skipped when the shared data folder is absent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from operators.geometry.gravity import angle_between_deg
from operators.geometry.lift import lift_depth
from operators.geometry.projection import backproject
from operators.stages.lift import LiftStage
from tests import rgbd_frames as rf

SUN_DIR = "mmdet3d_sunrgbd_tests"


@pytest.fixture(scope="module")
def root():
    return rf.shared_data_or_skip()


SEEDS = range(20)
# The QA ids, and ids that differ in their first 8 bytes (the stage seeded the search from those).
IDS = [f"sun2_copy{k}" for k in range(12)] + [f"{SUN_DIR}/000002"] + [f"{k:02d}-000002" for k in range(7)]


def _sun_truth(root, fid):
    """(frame, calibration height, up of the folder's floor check (n_ref, d_ref)) of a SUN frame."""
    f = rf.load_frame(root, SUN_DIR, fid)
    h_cal = json.loads((root / SUN_DIR / "derived" / "calib_gravity.json").read_text())[fid][
        "camera_height_above_floor_m"
    ]
    pts, _, _ = backproject(f.depth_m, f.K)
    band = np.abs(pts @ -f.g_cam + h_cal) < 0.05
    c = pts[band].mean(0)
    n_ref = np.linalg.svd(pts[band] - c, full_matrices=False)[2][2]
    d_ref = -float(n_ref @ c)
    return f, h_cal, (n_ref, d_ref) if d_ref > 0 else (-n_ref, -d_ref)


def _check_floors(heights, ups, g_cam, h_cal, n_ref, d_ref):
    heights, ups = np.asarray(heights), np.asarray(ups)
    # against the calibration (gravity within a few degrees; the height as the docstring says)
    assert max(angle_between_deg(u, -g_cam) for u in ups) < 3.5
    assert np.abs(heights - h_cal).max() < 0.11
    # against the depth's own floor plane (the folder's check), tightly
    assert max(angle_between_deg(u, n_ref) for u in ups) < 1.5
    assert np.abs(heights - d_ref).max() < 0.035
    # and the same floor whatever the seed: the search's plane is refit on all points (polish_floor;
    # before it, up to 0.1° and 6 mm apart here)
    mean_up = ups.mean(0) / np.linalg.norm(ups.mean(0))
    assert max(angle_between_deg(u, mean_up) for u in ups) < 0.02
    assert np.ptp(heights) < 0.001


@pytest.mark.parametrize("fid", ["000001", "000002", "000003", "000004"])
def test_sunrgbd_floor_found_for_every_seed(root, fid):
    f, h_cal, (n_ref, d_ref) = _sun_truth(root, fid)
    heights, ups = [], []
    for seed in SEEDS:
        lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None, seed=seed)  # GeometryError = the defect
        assert lr.world.gravity_method == "floor_plane"
        heights.append(lr.world.camera_height_m)
        ups.append(lr.world.R[2])
    _check_floors(heights, ups, f.g_cam, h_cal, n_ref, d_ref)


def _lifted_under(f, ids: list[str]) -> list[dict]:
    """The camera records of frame f lifted by the stage once under each id (every one must lift)."""
    n = len(ids)
    batch = {k: np.empty(n, dtype=object) for k in ("image", "K", "depth_metric", "valid_metric")}
    batch["image_id"] = np.array(ids, dtype=object)
    for i in range(n):
        batch["image"][i], batch["K"][i] = f.rgb, f.K
        batch["depth_metric"][i], batch["valid_metric"][i] = f.depth_m, f.valid
    out = list(LiftStage().scenes(batch))
    assert [err for _, _, err in out] == [""] * n
    return [scene["camera"] for _, scene, _ in out]


def test_sunrgbd_000002_lifted_under_twenty_image_ids(root):
    """The user's path: the lifting stage, which seeds the floor search (from the depth map; from the id before)."""
    f, h_cal, (n_ref, d_ref) = _sun_truth(root, "000002")
    cams = _lifted_under(f, IDS)
    assert {c["gravity_method"] for c in cams} == {"floor_plane"}
    ups = [-np.asarray(c["g_cam"]) for c in cams]
    _check_floors([c["camera_height_m"] for c in cams], ups, f.g_cam, h_cal, n_ref, d_ref)
    # The depth map seeds the search, not the id: twenty ids, one floor, exactly.
    assert len({(c["camera_height_m"], *c["g_cam"]) for c in cams}) == 1


def test_a_sparse_lidar_frame_under_other_ids_gets_the_same_floor(root):
    """QA: the same frame under other ids gave other floors. On a KITTI frame of metric3d_kitti_nyu_demo
    (projected LiDAR, no grid normals) the search picks among planes: under 12 seeds 22 cm apart in
    height. Seeded by the depth map, every id gets the one floor."""
    f = rf.load_frame(root, "metric3d_kitti_nyu_demo", "0000000005.png")
    cams = _lifted_under(f, [f"kitti/{k}" for k in range(6)])
    assert len({(c["camera_height_m"], *c["g_cam"]) for c in cams}) == 1
    assert 1.5 < cams[0]["camera_height_m"] < 1.9  # a KITTI camera, 1.65 m above the road


def test_kitti_road_plane_found_for_every_seed(root):
    """Road plane from projected LiDAR depth (no grid normals): the folder's LiDAR fit says 1.72 m."""
    f = rf.load_frame(root, "mmdet3d_kitti_demo", "000008")
    calib = json.loads((root / "mmdet3d_kitti_demo" / "derived" / "000008_calib_and_labels.json").read_text())
    n_ref = -np.asarray(calib["ground_plane_cam"]["normal"])  # theirs points down: flip to up
    heights = []
    for seed in SEEDS:
        lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None, seed=seed)
        heights.append(lr.world.camera_height_m)
        assert angle_between_deg(lr.world.R[2], n_ref) < 1.0
    assert np.abs(np.asarray(heights) - 1.72).max() < 0.03


def test_unidepth_small_floor_found_for_every_seed(root):
    """The NYU v2 living room of unidepth_demo: floor only between an ottoman and a table (≈2 % of
    the points; no gravity truth). The former search never found it; now every seed finds the same
    floor, at the height of the other NYU v2 frames' camera (1.43–1.47 m)."""
    f = rf.load_frame(root, "unidepth_demo", "rgb.png")
    heights, ups = [], []
    for seed in SEEDS:
        lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None, seed=seed)
        heights.append(lr.world.camera_height_m)
        ups.append(lr.world.R[2])
    ups = np.asarray(ups)
    mean_up = ups.mean(0) / np.linalg.norm(ups.mean(0))
    assert (
        max(angle_between_deg(u, mean_up) for u in ups) < 0.1
    )  # 0.3°, 18 mm before the refit on all points (rgbd.yaml)
    assert np.ptp(heights) < 0.005
    assert 1.40 < np.median(heights) < 1.50


@pytest.mark.parametrize(
    "source, fid",
    [
        ("open3d_other_formats", "TUM"),
        ("open3d_other_formats", "NYU_raw"),
        ("metric3d_kitti_nyu_demo", "rgb_00000.jpg"),
    ],
)
def test_the_same_kinect_frame_gives_the_same_floor_under_any_seed(root, source, fid):
    """QA: 23 copies of one TUM frame under other ids gave camera heights 3 cm and gravities 1° apart (the
    search runs on a sample the id seeds). The plane found is refit on all the points (polish_floor):
    measured 0.03° / 0.9 mm on TUM with configs/rgbd.yaml's filters, where it was 0.53° / 20 mm."""
    from operators.geometry.lift import FilterConfig

    f = rf.load_frame(root, source, fid)
    cfg = FilterConfig(near_m=0.1, far_m=10.0, normal_smooth_px=3)  # configs/rgbd.yaml's
    heights, ups = [], []
    for seed in range(12):
        lr = lift_depth(f.rgb, f.depth_m, f.valid, f.K, None, cfg=cfg, seed=seed * 7919)
        heights.append(lr.world.camera_height_m)
        ups.append(lr.world.R[2])
    ups = np.asarray(ups)
    mean_up = ups.mean(0) / np.linalg.norm(ups.mean(0))
    assert max(angle_between_deg(u, mean_up) for u in ups) < 0.2
    assert np.ptp(heights) < 0.005
