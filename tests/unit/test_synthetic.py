"""The synthetic scene generator against exact geometry it does not use to render.

Every check back-projects the rendered depth with our own small helper (P = d·K⁻¹[u, v, 1],
u = col, v = row) and moves it to the world with the scene's R, t, so a wrong sign anywhere
(pose, K, depth kind, roll/pitch) shows up as points off their surfaces.
"""

from __future__ import annotations

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from operators.geometry.errors import GeometryError
from operators.geometry.synthetic import (
    CATEGORIES,
    SURFACE_CEILING,
    SURFACE_NONE,
    SURFACE_OBJECT,
    SceneObject,
    make_scene,
    noisy_metric,
    relative_from_metric,
)

TOL_M = 1e-4


def world_points(scene, mask: np.ndarray) -> np.ndarray:
    """(M, 3) world points of the pixels in mask (H, W): P_cam = d·K⁻¹[u, v, 1], P_w = R·P_cam + t."""
    rows, cols = np.nonzero(mask)
    d = scene.depth_m[rows, cols].astype(np.float64)
    uv1 = np.column_stack([cols, rows, np.ones_like(cols)]).astype(np.float64)
    p_cam = d[:, None] * (uv1 @ np.linalg.inv(scene.K).T)
    return p_cam @ scene.R_world_from_cam.T + scene.t_world_from_cam


SCENES = [
    dict(seed=0),
    dict(seed=1, roll_deg=8.0, pitch_deg=25.0, room=False, n_objects=6),
    dict(seed=2, roll_deg=-6.0, pitch_deg=-5.0, camera_height_m=1.1, fov_deg=80.0),
    dict(seed=3, width=200, height=300, principal_point=(110.0, 140.0), room_yaw_deg=30.0),
]


@pytest.fixture(scope="module", params=SCENES, ids=lambda p: f"seed{p['seed']}")
def scene(request):
    return make_scene(**request.param)


def test_floor_and_ceiling_points_lie_on_their_planes(scene):
    floor = scene.floor_mask & scene.valid
    assert floor.sum() > 0.1 * floor.size
    z = world_points(scene, floor)[:, 2]
    assert np.abs(z).max() < TOL_M
    ceiling = (scene.surface_map == SURFACE_CEILING) & scene.valid
    if ceiling.any():
        assert np.abs(world_points(scene, ceiling)[:, 2] - 3.0).max() < TOL_M


def test_object_points_lie_on_their_surfaces(scene):
    assert len(scene.objects) > 0
    for idx, obj in enumerate(scene.objects):
        mask = (scene.instance_map == idx) & scene.valid
        assert mask.any(), f"object {idx} ({obj.category}) is not visible"
        p = world_points(scene, mask)
        rel = p[:, :2] - np.asarray(obj.center_xy)
        if obj.kind == "box":
            c, s = np.cos(obj.yaw), np.sin(obj.yaw)
            local = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
            half = np.array([obj.size[0] / 2, obj.size[1] / 2])
            # Inside the box, and on one of its five visible-able faces (4 sides, top).
            gap_xy = half - np.abs(local)
            gap_top = obj.size[2] - p[:, 2]
            assert gap_xy.min() > -TOL_M and gap_top.min() > -TOL_M and p[:, 2].min() > -TOL_M
            on_face = np.minimum(gap_xy.min(axis=1), gap_top)
            assert np.abs(on_face).max() < TOL_M
        else:
            r, h = obj.size
            radial = np.linalg.norm(rel, axis=1)
            on_side = (np.abs(radial - r) < TOL_M) & (p[:, 2] > -TOL_M) & (p[:, 2] < h + TOL_M)
            on_cap = (np.abs(p[:, 2] - h) < TOL_M) & (radial < r + TOL_M)
            assert (on_side | on_cap).all()


def test_pose_is_a_rotation_consistent_with_gravity(scene):
    R, t, g = scene.R_world_from_cam, scene.t_world_from_cam, scene.g_cam
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(g, R.T @ np.array([0.0, 0.0, -1.0]), atol=1e-12)
    assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(t, [0.0, 0.0, scene.camera_height_m])
    # World x is the camera x axis projected onto the horizontal plane: no world-y component.
    cam_x_in_world = R[:, 0]
    assert abs(cam_x_in_world[1]) < 1e-12 and cam_x_in_world[0] > 0
    r, p = np.radians(scene.roll_deg), np.radians(scene.pitch_deg)
    np.testing.assert_allclose(g, [np.sin(r) * np.cos(p), np.cos(r) * np.cos(p), np.sin(p)], atol=1e-12)
    # Floor normals point up: −g in the camera frame.
    floor_n = scene.normal_cam[scene.floor_mask]
    np.testing.assert_allclose(floor_n, np.broadcast_to(-g, floor_n.shape), atol=1e-6)


def test_maps_are_consistent(scene):
    assert scene.rgb.dtype == np.uint8 and scene.rgb.shape == scene.depth_m.shape + (3,)
    assert scene.depth_m.dtype == np.float32 and scene.instance_map.dtype == np.int32
    assert (scene.depth_m[~scene.valid] == 0).all() and (scene.depth_m[scene.valid] > 0).all()
    assert ((scene.instance_map >= 0) == (scene.surface_map == SURFACE_OBJECT)).all()
    nothing = scene.surface_map == SURFACE_NONE
    assert not (scene.valid & nothing).any()
    assert np.linalg.norm(scene.normal_cam[~nothing], axis=-1) == pytest.approx(1.0, abs=1e-5)
    # Normals face the camera: n·(ray direction) < 0.
    rows, cols = np.nonzero(~nothing)
    rays = np.column_stack([cols, rows, np.ones_like(cols)]) @ np.linalg.inv(scene.K).T
    assert (np.einsum("ij,ij->i", rays, scene.normal_cam[rows, cols]) < 0).all()
    # Textured, not flat: many distinct colours on the floor alone.
    assert len(np.unique(scene.rgb[scene.floor_mask].reshape(-1, 3), axis=0)) > 50


def test_room_is_closed_and_open_scene_has_sky():
    closed = make_scene(seed=4, pitch_deg=-15.0)
    assert closed.valid.all()
    open_ = make_scene(seed=4, pitch_deg=-15.0, room=False)
    sky = open_.surface_map == SURFACE_NONE
    assert sky[0].all() and not open_.valid[sky].any() and (open_.instance_map[sky] == -1).all()


def test_objects_do_not_intersect_and_are_all_visible():
    for seed in range(5):
        sc = make_scene(seed=seed, n_objects=5)
        counts = np.bincount(sc.instance_map.ravel() + 1, minlength=len(sc.objects) + 1)[1:]
        assert len(sc.objects) == 5 and (counts >= 0.002 * sc.rgb.shape[0] * sc.rgb.shape[1]).all()
        for i, a in enumerate(sc.objects):
            for b in sc.objects[i + 1 :]:
                dist = np.hypot(a.center_xy[0] - b.center_xy[0], a.center_xy[1] - b.center_xy[1])
                assert dist > a.footprint_radius_m + b.footprint_radius_m


def test_tops_sit_at_the_known_heights():
    objs = [
        SceneObject("chair", "box", (0.6, 3.0), 0.4, (0.5, 0.5, 0.9), (150, 90, 40)),
        SceneObject("potted plant", "cylinder", (-0.8, 2.6), 0.0, (0.2, 0.6), (40, 150, 60)),
        SceneObject("dining table", "box", (0.0, 4.5), -0.2, (1.4, 0.8, 0.75), (170, 130, 80)),
    ]
    sc = make_scene(seed=0, objects=objs, pitch_deg=20.0, roll_deg=3.0, width=480, height=360)
    up_cam = -sc.g_cam
    for idx, obj in enumerate(objs):
        mask = (sc.instance_map == idx) & sc.valid
        z = world_points(sc, mask)[:, 2]
        assert z.max() == pytest.approx(obj.height_m, abs=TOL_M)
        top = mask & (sc.normal_cam @ up_cam > 0.999)
        assert top.sum() > 50, "the top face should be seen from a camera above it"
        np.testing.assert_allclose(world_points(sc, top)[:, 2], obj.height_m, atol=TOL_M)


def test_pitch_down_moves_the_horizon_up_exactly():
    # Infinite floor, no objects: pixel (row, col) sees the floor iff its ray points below the horizon.
    fracs = []
    for pitch in (-10.0, 0.0, 12.5):
        sc = make_scene(seed=0, room=False, n_objects=0, roll_deg=0.0, pitch_deg=pitch, max_depth_m=np.inf)
        f, cy = sc.K[1, 1], sc.K[1, 2]
        horizon_v = cy - f * np.tan(np.radians(pitch))
        first_floor_row = np.argmax(sc.valid, axis=0)
        assert (first_floor_row == np.floor(horizon_v) + 1).all()
        fracs.append(sc.valid.mean())
    assert fracs[0] < fracs[1] < fracs[2]


def test_positive_roll_raises_the_right_end_of_the_horizon():
    sc = make_scene(seed=0, room=False, n_objects=0, roll_deg=10.0, pitch_deg=5.0, max_depth_m=np.inf)
    g, K = sc.g_cam, sc.K
    u = np.arange(sc.rgb.shape[1])
    x = (u - K[0, 2]) / K[0, 0]
    # Below the horizon g·K⁻¹[u, v, 1] > 0.
    horizon_v = K[1, 2] - K[1, 1] * (g[0] * x + g[2]) / g[1]
    first_floor_row = np.argmax(sc.valid, axis=0)
    not_on_a_row = np.abs(horizon_v - np.round(horizon_v)) > 1e-6
    assert (first_floor_row == np.floor(horizon_v) + 1)[not_on_a_row].all()
    assert first_floor_row[-1] < first_floor_row[0] - 20
    # A plumb line hanging in front of the camera points down-right in the image.
    top = np.array([0.0, 3.0, 1.5])
    pts = np.stack([top, top - [0.0, 0.0, 1.0]])
    p_cam = (pts - sc.t_world_from_cam) @ sc.R_world_from_cam
    uv = (p_cam @ K.T)[:, :2] / p_cam[:, 2:]
    du, dv = uv[1] - uv[0]
    assert dv > 0 and du > 0


def test_coco_annotations_round_trip_to_the_instance_map():
    sc = make_scene(seed=5, n_objects=5)
    anns = sc.coco_annotations(image_id=42)
    boxes = sc.coco_annotations(image_id=42, boxes_only=True)
    assert len(anns) == len(boxes) == len(sc.objects)
    cat_ids = {c["id"] for c in sc.categories}
    assert sc.categories == [dict(c) for c in CATEGORIES]
    for ann, box in zip(anns, boxes, strict=True):
        idx = ann["id"] - 1
        mask = sc.instance_map == idx
        assert isinstance(ann["segmentation"]["counts"], str)
        np.testing.assert_array_equal(mask_utils.decode(ann["segmentation"]).astype(bool), mask)
        assert ann["area"] == mask.sum() == mask_utils.area(ann["segmentation"])
        rows, cols = np.nonzero(mask)
        expected = [cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1]
        assert ann["bbox"] == expected == mask_utils.toBbox(ann["segmentation"]).tolist()
        assert ann["category_id"] == sc.objects[idx].category_id and ann["category_id"] in cat_ids
        assert ann["image_id"] == 42 and ann["iscrowd"] == 0
        assert box["segmentation"] == [] and box["bbox"] == ann["bbox"]
        assert box["area"] == ann["bbox"][2] * ann["bbox"][3]


def test_hidden_object_gets_no_annotation():
    front = SceneObject("refrigerator", "box", (0.0, 2.5), 0.0, (1.2, 0.7, 1.9), (200, 200, 200))
    hidden = SceneObject("suitcase", "box", (0.0, 4.0), 0.0, (0.4, 0.25, 0.6), (60, 70, 140))
    sc = make_scene(seed=0, objects=[front, hidden], pitch_deg=0.0, roll_deg=0.0)
    assert not (sc.instance_map == 1).any()
    assert [a["id"] for a in sc.coco_annotations()] == [1]


def test_deterministic_per_seed():
    a, b, c = make_scene(seed=11), make_scene(seed=11), make_scene(seed=12)
    for name in ("rgb", "depth_m", "valid", "instance_map", "normal_cam", "K", "g_cam"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.objects == b.objects and a.objects != c.objects
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_bad_inputs_raise():
    with pytest.raises(GeometryError, match="roll"):
        make_scene(roll_deg=90.0)
    with pytest.raises(GeometryError, match="ceiling"):
        make_scene(camera_height_m=3.5)
    with pytest.raises(GeometryError, match="category"):
        SceneObject("unicorn", "box", (0, 3), 0.0, (1, 1, 1), (0, 0, 0))
    with pytest.raises(GeometryError, match="sizes"):
        SceneObject("chair", "cylinder", (0, 3), 0.0, (1, 1, 1), (0, 0, 0))


# ---- degradations --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def gt():
    sc = make_scene(seed=6, room=False)
    return sc.depth_m, sc.valid


@pytest.mark.parametrize(
    "kind, scale, shift",
    [
        ("scale_invariant_depth", 3.0, 0.0),
        ("affine_invariant_depth", 0.4, 1.5),
        ("affine_invariant_disparity", 2.0, -0.1),
    ],
)
def test_relative_from_metric_has_the_stated_model(gt, kind, scale, shift):
    depth, valid = gt
    rel, params = relative_from_metric(depth, valid, kind, scale=scale, shift=shift)
    assert rel.dtype == np.float32 and (rel[~valid] == 0).all()
    d = depth[valid].astype(np.float64)
    forward = {
        "scale_invariant_depth": d / scale,
        "affine_invariant_depth": scale * d + shift,
        "affine_invariant_disparity": scale / d + shift,
    }[kind]
    np.testing.assert_allclose(rel[valid], forward, rtol=1e-6)
    target = 1.0 / d if kind == "affine_invariant_disparity" else d
    recovered = params["metric_scale"] * rel[valid].astype(np.float64) + params["metric_shift"]
    np.testing.assert_allclose(recovered, target, rtol=1e-5, atol=1e-6)
    assert params["kind"] == kind and params["scale"] == scale and params["shift"] == shift


def test_relative_from_metric_rejects_bad_input(gt):
    depth, valid = gt
    with pytest.raises(GeometryError, match="kind"):
        relative_from_metric(depth, valid, "disparity")
    with pytest.raises(GeometryError, match="shift"):
        relative_from_metric(depth, valid, "scale_invariant_depth", scale=2.0, shift=1.0)
    with pytest.raises(GeometryError, match="> 0"):
        relative_from_metric(np.zeros_like(depth), valid, "affine_invariant_depth")


def test_noisy_metric_noise_and_bias(gt):
    depth, valid = gt
    noisy = noisy_metric(depth, valid, rel_noise=0.05, bias=1.2, rng=3)
    assert noisy.dtype == np.float32 and (noisy[~valid] == 0).all()
    ratio = noisy[valid] / depth[valid]
    assert ratio.mean() == pytest.approx(1.2, abs=0.002)
    assert ratio.std() == pytest.approx(1.2 * 0.05, rel=0.05)
    np.testing.assert_array_equal(noisy, noisy_metric(depth, valid, rel_noise=0.05, bias=1.2, rng=3))
    assert not np.array_equal(noisy, noisy_metric(depth, valid, rel_noise=0.05, bias=1.2, rng=4))


def test_noisy_metric_blur_smears_edges_without_bleeding_invalid_zeros(gt):
    depth, valid = gt
    blurred = noisy_metric(depth, valid, rel_noise=0.0, blur_px=2.0)
    assert (blurred[~valid] == 0).all()
    assert blurred[valid].min() >= depth[valid].min() - 1e-4  # no zeros averaged in at the sky
    assert np.abs(blurred - depth)[valid].max() > 0.3  # object/floor edges are smeared


def test_screen_rectangle_culling_changes_nothing(monkeypatch):
    import operators.geometry.synthetic as synthetic

    kw = dict(seed=9, n_objects=6, pitch_deg=28.0, roll_deg=-7.0)  # near objects cut by the border
    culled = make_scene(**kw)
    monkeypatch.setattr(synthetic, "_screen_rect", lambda *a, **k: None)
    full = make_scene(**kw)
    np.testing.assert_array_equal(culled.instance_map, full.instance_map)
    np.testing.assert_array_equal(culled.depth_m, full.depth_m)
