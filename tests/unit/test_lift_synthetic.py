"""The whole CPU lifting path on synthetic scenes with exact ground truth."""

import json

import numpy as np
import pytest

from operators.geometry.gravity import angle_between_deg
from operators.geometry.lift import FilterConfig, fuse_depth, lift_depth
from operators.geometry.synthetic import SceneObject, make_scene, noisy_metric, relative_from_metric
from operators.stages.lift import LiftStage

OBJECTS = (
    SceneObject("chair", "box", (-1.2, 3.2), 0.3, (0.5, 0.5, 0.9), (150, 90, 40)),
    SceneObject("dining table", "box", (0.6, 4.0), -0.2, (1.4, 0.8, 0.75), (170, 130, 80)),
    SceneObject("person", "cylinder", (1.9, 5.5), 0.0, (0.22, 1.7), (200, 90, 70)),
)


def _scene(**kw):
    args = dict(seed=3, width=640, height=480, camera_height_m=1.6, roll_deg=4.0, pitch_deg=18.0, objects=OBJECTS)
    args.update(kw)
    return make_scene(**args)


def test_floor_is_z0_within_1mm_and_level_within_0p1deg():
    s = _scene()
    res = lift_depth(s.rgb, s.depth_m, s.valid, s.K, s.g_cam)
    floor = s.floor_mask[res.rows, res.cols]
    z = res.coord[floor, 2]
    assert np.abs(z).max() < 1e-3
    assert res.world.camera_height_m == pytest.approx(1.6, abs=1e-3)
    # floor normal from the depth grid, in the world frame
    n = np.median(res.normal[floor], axis=0)
    assert angle_between_deg(n, [0, 0, 1]) < 0.1
    # the lifted frame equals the generator's (same world convention)
    np.testing.assert_allclose(res.world.R, s.R_world_from_cam, atol=1e-9)


def _normal_errors_deg(s, depth, radius):
    res = lift_depth(s.rgb, depth, s.valid, s.K, s.g_cam, FilterConfig(normal_smooth_px=radius))
    truth = s.normal_cam[res.rows, res.cols] @ s.R_world_from_cam.T
    return np.degrees(np.arccos(np.clip(np.sum(res.normal * truth, axis=1), -1, 1)))


def test_normals_of_sensor_like_depth_are_taken_on_smoothed_disparity():
    """Depth rounded to millimetres with a Kinect-like noise (σ = 0.7 mm · z²): 1-pixel normals are a
    median ~38° off the surfaces' (QA: 23-44° on the real RGB-D frames), 3.5° on the disparity
    averaged over 7×7 windows; on exact depth the planes keep their normals (the mean of an affine
    disparity is the plane's), only creases blur."""
    s = _scene()
    rng = np.random.default_rng(0)
    noisy = np.round((s.depth_m + rng.normal(0, 1, s.depth_m.shape) * 0.7e-3 * s.depth_m**2) * 1000) / 1000
    sensor = np.where(s.valid, noisy, 0).astype(np.float32)
    assert np.median(_normal_errors_deg(s, sensor, 0)) > 25
    assert np.median(_normal_errors_deg(s, sensor, 3)) < 6
    exact0, exact3 = _normal_errors_deg(s, s.depth_m, 0), _normal_errors_deg(s, s.depth_m, 3)
    assert np.median(exact0) < 0.05 and np.median(exact3) < 0.05
    assert np.mean(exact3 > 5) < 0.05  # creases within the window: 3.8 % of the points here (2.0 % unsmoothed)


def test_the_normals_script_finds_a_scenes_planes_and_their_normals():
    """scripts/normals_real.py judges real frames' normals against their largest planes: on a synthetic
    scene its planes are the floor and walls, and their normals the scene's."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("normals_real", Path(__file__).parents[2] / "scripts/normals_real.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = _scene(width=320, height=240)
    res = lift_depth(s.rgb, s.depth_m, s.valid, s.K, s.g_cam)
    labels = mod.planes(res.coord.astype(np.float64))
    surface = s.surface_map[res.rows, res.cols]
    for p in range(3):
        on = labels == p
        assert on.sum() > 2_500 and np.bincount(surface[on]).max() > 0.98 * on.sum()  # one kind of surface
        truth = np.median(s.normal_cam[res.rows, res.cols][on] @ s.R_world_from_cam.T, axis=0)
        assert angle_between_deg(np.abs(mod.plane_normal(res.coord[on].astype(np.float64))), np.abs(truth)) < 0.5


def test_floor_plane_fallback_without_gravity():
    s = _scene()
    res = lift_depth(s.rgb, s.depth_m, s.valid, s.K, None)
    assert res.world.gravity_method == "floor_plane"
    assert angle_between_deg(res.world.g_cam, s.g_cam) < 0.1
    floor = s.floor_mask[res.rows, res.cols]
    assert np.abs(res.coord[floor, 2]).max() < 5e-3


@pytest.mark.parametrize(
    "kind,scale,shift",
    [
        ("scale_invariant_depth", 3.0, 0.0),
        ("affine_invariant_depth", 0.4, 1.5),
        ("affine_invariant_disparity", 2.0, 0.1),
    ],
)
def test_calibrated_scale_within_half_percent_with_noisy_metric(kind, scale, shift):
    s = _scene()
    rel, _ = relative_from_metric(s.depth_m, s.valid, kind, scale, shift)
    metric = noisy_metric(s.depth_m, s.valid, rel_noise=0.05, blur_px=1.0, rng=7)
    depth, valid, cal = fuse_depth(rel, kind, metric, s.valid)
    ratio = depth[valid & s.valid] / s.depth_m[valid & s.valid]
    assert abs(np.median(ratio) - 1) < 0.005, (cal.method, np.median(ratio))
    assert cal.method == {"scale_invariant_depth": "mean_ratio"}.get(kind, cal.method)


def _lift_scene(s, anns, **stage_kw):
    n = 1
    batch = {
        "image_id": np.array(["synthetic/3"], dtype=object),
        "image": np.empty(n, dtype=object),
        "K": np.empty(n, dtype=object),
        "depth_metric": np.empty(n, dtype=object),
        "valid_metric": np.empty(n, dtype=object),
        "g_cam": np.empty(n, dtype=object),
        "gravity_method": np.array(["input"], dtype=object),
        "annotations": np.array([json.dumps(anns)], dtype=object),
        "error": np.array([""], dtype=object),
    }
    batch["image"][0], batch["K"][0] = s.rgb, s.K
    batch["depth_metric"][0], batch["valid_metric"][0], batch["g_cam"][0] = s.depth_m, s.valid, s.g_cam
    stage = LiftStage(categories=s.categories, **stage_kw)
    [(_, scene, err)] = list(stage.scenes(batch))
    assert err == "", err
    return scene


def test_object_heights_within_1_percent_and_boxes_contain_objects():
    s = _scene()
    scene = _lift_scene(s, s.coco_annotations())
    assert len(scene["objects"]) == 3
    for obj in scene["objects"]:
        truth = OBJECTS[obj["annotation_id"] - 1]
        assert obj["category"] == truth.category
        assert obj["height_m"] == pytest.approx(truth.height_m, rel=0.01), obj["category"]
        # the object's visible points lie inside its axis-aligned box (with a 1 cm margin)
        pts = scene["coord"][scene["instance"] == obj["instance"]]
        c, size = np.array(obj["aabb"]["center"]), np.array(obj["aabb"]["size"])
        assert np.all(np.abs(pts - c) <= size / 2 + 0.01)
        # and the box lies within the true object's extent (it sees only the visible part)
        corners = truth.corners_world()
        assert np.all(c - size / 2 >= corners.min(0) - 0.01) and np.all(c + size / 2 <= corners.max(0) + 0.01)
    # per-point labels follow the generator's instance map
    inst_truth = s.instance_map[s.depth_m > 0]
    assert (scene["instance"] >= 0).sum() <= (inst_truth >= 0).sum()
    cat_names = [c["name"] for c in s.categories]
    for obj in scene["objects"]:
        seg = scene["segment"][scene["instance"] == obj["instance"]]
        assert np.all(seg == cat_names.index(obj["category"]))


@pytest.mark.parametrize("yaw", [0.2, 0.7, 1.1, -0.4])
@pytest.mark.parametrize("distance_m", [12.0, 40.0])
def test_a_box_taller_than_the_camera_gets_its_yaw(yaw, distance_m):
    """A 3 × 1.5 × 2 m box, 12 or 40 m away, from a camera 1.5 m high: its top is hidden, so its
    points outline a right triangle, whose rectangles along the legs and along the hypotenuse tie.
    The yaw came out 13-27° off in each of these (QA); the box's own faces now decide it."""
    obj = SceneObject("couch", "box", (2.0, distance_m), yaw, (3.0, 1.5, 2.0), (120, 120, 200))
    s = make_scene(
        seed=1,
        camera_height_m=1.5,
        roll_deg=0.0,
        pitch_deg=2.0,
        room=False,
        objects=(obj,),
        width=640,
        height=480,
        max_depth_m=120.0,
    )
    (o,) = _lift_scene(s, s.coco_annotations())["objects"]
    err = (o["yaw_box"]["yaw"] - yaw + np.pi / 2) % np.pi - np.pi / 2
    assert abs(err) < np.radians(1.0), np.degrees(err)
    assert o["yaw_box"]["size"][0] == pytest.approx(3.0, abs=0.15)  # it sees only part of the far face


def test_a_mask_whose_points_all_went_to_an_overlapping_mask_says_so():
    """Two identical masks: the lower index wins every pixel; the other's entry read "no points
    survived filtering" although its pixels had (QA). A mask on nothing kept still says that."""
    s = _scene()
    first = s.coco_annotations()[0]
    twin = dict(first, id=99)
    sky = dict(first, id=98, segmentation=[[0, 0, 3, 0, 3, 3, 0, 3]], bbox=[0, 0, 3, 3])  # the image's corner
    dvalid = s.valid.copy()
    dvalid[:4, :4] = False  # nothing there is lifted
    s = type(s)(**{**s.__dict__, "valid": dvalid})
    objs = _lift_scene(s, [first, twin, sky])["objects"]
    assert objs[0]["n_points"] > 1000 and objs[1]["n_points"] == 0
    assert objs[1]["reason"] == f"its {objs[0]['n_points']} point(s) all went to overlapping masks " + (
        "(a pixel goes to the smallest mask covering it, ties to the lower annotation index)"
    )
    assert objs[2]["n_points"] == 0 and objs[2]["reason"] == "no points survived filtering"


def test_small_objects_keep_their_height():
    """The same room at 96 × 72: the objects span 8-25 pixel rows. Their points sit in levels one
    pixel footprint apart, which the spread-relative gap rule alone read as gaps: the table came
    out 2 mm tall (and 0.75 m at 128 px wide). Within two footprints at each object's distance."""
    s = _scene(width=96, height=72)
    scene = _lift_scene(s, s.coco_annotations())
    assert len(scene["objects"]) == 3
    f = min(s.K[0, 0], s.K[1, 1])
    cam = np.asarray(scene["camera"]["t"])  # the camera centre in the world
    for obj in scene["objects"]:
        truth = OBJECTS[obj["annotation_id"] - 1]
        distance = np.linalg.norm(truth.corners_world().mean(0)[:2] - cam[:2])
        assert obj["reason"] is None and obj["height_m"] == pytest.approx(truth.height_m, abs=2 * distance / f), obj


def test_boxes_only_annotations_get_frustum_boxes():
    s = _scene()
    scene = _lift_scene(s, s.coco_annotations(boxes_only=True))
    for obj in scene["objects"]:
        truth = OBJECTS[obj["annotation_id"] - 1]
        assert obj["box_method"] == "frustum"
        c, size = np.array(obj["aabb"]["center"]), np.array(obj["aabb"]["size"])
        centre_true = truth.corners_world().mean(0)
        # the frustum box encloses the object's visible centre column (a loose box by design)
        assert np.all(np.abs(centre_true[:2] - c[:2]) <= size[:2] / 2 + 0.05)
    assert (scene["instance"] == -1).all()  # no masks: no per-point labels


def test_filter_counts_recorded_and_edges_removed():
    s = _scene()
    res = lift_depth(s.rgb, s.depth_m, s.valid, s.K, s.g_cam, FilterConfig(edge_rtol=0.04))
    c = res.counts
    assert c["pixels"] == 640 * 480
    assert c["kept"] == len(res.coord)
    assert c["pixels"] - c["invalid"] - c["range"] - c["edges"] - c["flying"] == c["kept"]
    assert c["edges"] > 0
    # no kept point sits on a silhouette pixel: its 3x3 neighbourhood has a consistent depth
    assert np.isfinite(res.coord).all() and np.isfinite(res.normal).all()


def test_min_points_fails_a_near_empty_scene_with_its_count():
    """filters.min_points: a scene that keeps a handful of points (most of the image beyond far_m,
    sky) fails with the count instead of being committed as a scene of 4 points. The check counts
    what is left after every filter, the voxel grid's too; 1 (the default) keeps any point."""
    from operators.geometry.errors import GeometryError

    s = _scene(width=64, height=48)
    few = np.zeros_like(s.valid)
    few[20:22, 30:32] = s.valid[20:22, 30:32]
    assert few.sum() == 4
    res = lift_depth(s.rgb, s.depth_m, few, s.K, s.g_cam, FilterConfig(edge_rtol=None, flying_rtol=None))
    assert len(res.coord) == 4  # the old behaviour, and the default's
    # With what each filter dropped (QA: an all-zero depth map read only "no valid points left").
    msg = r"^only 4 point\(s\) left after filtering, fewer than filters.min_points \(5\)"
    msg += r" \(of 3072 pixels: 3068 without a valid depth\)$"
    with pytest.raises(GeometryError, match=msg):
        lift_depth(s.rgb, s.depth_m, few, s.K, s.g_cam, FilterConfig(edge_rtol=None, flying_rtol=None, min_points=5))
    whole = lift_depth(s.rgb, s.depth_m, s.valid, s.K, s.g_cam, FilterConfig(voxel_m=0.5))
    n = whole.counts["kept"]  # the voxel grid leaves far fewer points than pixels kept
    assert n < whole.counts["pixels"] - whole.counts["invalid"] - whole.counts["range"] - whole.counts["edges"] - 1
    with pytest.raises(GeometryError, match=f"only {n} point"):
        lift_depth(s.rgb, s.depth_m, s.valid, s.K, s.g_cam, FilterConfig(voxel_m=0.5, min_points=n + 1))
    with pytest.raises(GeometryError, match=r"^no valid points left after filtering \(of 3072 pixels: 3072 without"):
        lift_depth(s.rgb, s.depth_m, np.zeros_like(s.valid), s.K, s.g_cam, FilterConfig(min_points=5))
    far = FilterConfig(far_m=0.5)  # every depth beyond far_m
    with pytest.raises(
        GeometryError, match=r"^no valid points .* \(of 3072 pixels: 3072 outside filters.near_m-far_m\)$"
    ):
        lift_depth(s.rgb, s.depth_m, s.valid, s.K, s.g_cam, far)
