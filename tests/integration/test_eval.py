"""`lift3d eval` on the real RGB-D frames of ../shared/data, in process (no Ray).

(a) With the ground truth itself as input (depth, K, gravity from the manifest) every error is
    ~0. (b) With deliberately degraded inputs (the `fake` backends, a wrong K column) each error
    moves the way the degradation says: these are checks of the evaluation and of fusion, not
    model accuracies (no weights here). Skipped when the shared data folder is absent.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from operators.geometry.fusion import METHODS_FOR_KIND
from pipeline import rgbd_readers
from pipeline.config import ConfigError, load_config
from pipeline.eval import eval_command, evaluate, format_report, load_gt_rows, write_manifest

SUN = ["mmdet3d_sunrgbd_tests/*"]
# One frame per dataset family: TUM, NYU v2, KITTI raw (semi-dense), SUN RGB-D.
MIXED = [
    "open3d_other_formats/TUM",
    "metric3d_kitti_nyu_demo/rgb_00000.jpg",
    "metric3d_kitti_nyu_demo/0000000050.png",
    "mmdet3d_sunrgbd_tests/000001",
]
INPUT = {
    "intrinsics": {"backend": "input", "column": "K"},
    "metric_depth": {"backend": "input", "column": "depth"},
}
NOISY_METRIC = {"backend": "fake", "column": "depth", "options": {"rel_noise": 0.1, "blur_px": 2.0}}


@pytest.fixture(scope="module")
def gt():
    root = rgbd_readers.shared_data_root()
    if root is None:
        pytest.skip(f"shared reference data not found (set ${rgbd_readers.ENV_VAR} or use ../shared/data)")
    return root / "rgbd_manifest.json"


UNUSED = {"source": {"type": "folder", "path": "unused"}, "output": "unused"}  # eval reads --gt instead


def _cfg(stages: dict, **extra):
    return load_config({**UNUSED, "stages": stages, **extra})


def _by_id(report: dict) -> dict:
    return {f["image_id"]: f for f in report["frames"]}


@pytest.fixture(scope="module")
def exact(gt):
    """All frames, depth and K from the ground truth; gravity from the floor (most frames have none)."""
    return evaluate(_cfg(INPUT), gt)


def test_rgbd_manifest_conversion(gt):
    rows, cats = load_gt_rows(gt)
    by = {r["image_id"]: r for r in rows}
    assert len(rows) == len(json.loads(gt.read_text())) >= 12
    assert {c["name"] for c in cats} >= {"bed", "night_stand"}
    sun = by["mmdet3d_sunrgbd_tests/000001"]
    np.testing.assert_allclose(np.linalg.norm(sun["g_cam"]), 1.0)
    assert abs(sun["camera_height_m"] - 1.232) < 1e-3  # the folder's floor check
    assert len(sun["boxes_3d"]) == len(sun["annotations"]) == 6
    kitti = by["mmdet3d_kitti_demo/000008"]
    assert abs(kitti["camera_height_m"] - 1.723) < 1e-3 and "g_cam" not in kitti
    assert len(kitti["boxes_3d"]) == 6  # the DontCare instances are dropped
    assert "boxes_3d" not in by["open3d_other_formats/TUM"]
    # NYU's toolbox intrinsics are 1-based (rgb_plane2rgb_world.m: meshgrid(1:640) - cx_rgb): read 0-based
    raw = {f"{e['source']}/{e['id']}": np.asarray(e["K"]) for e in json.loads(gt.read_text())}
    for iid in ("metric3d_kitti_nyu_demo/rgb_00000.jpg", "unidepth_demo/rgb.png", "open3d_other_formats/NYU_raw"):
        K = np.asarray(by[iid]["K"])
        np.testing.assert_allclose(K[:2, 2], raw[iid][:2, 2] - 1.0)
        np.testing.assert_array_equal(K[[0, 1], [0, 1]], raw[iid][[0, 1], [0, 1]])
    for iid in ("open3d_other_formats/TUM", "mmdet3d_sunrgbd_tests/000001", "mmdet3d_kitti_demo/000008"):
        np.testing.assert_array_equal(by[iid]["K"], raw[iid])  # already 0-based: as the manifest has them


def test_ground_truth_inputs_give_zero_errors(exact):
    frames = _by_id(exact)
    assert len(frames) >= 12
    # The only failures allowed: frames without gravity whose floor the RANSAC cannot find.
    assert all("no floor/ground plane found" in f["error"] for f in exact["failed"]), exact["failed"]
    assert {"open3d_other_formats/TUM", "metric3d_kitti_nyu_demo/0000000050.png"} <= frames.keys()
    for iid, f in frames.items():
        # Both sides decode the same PNG, so only float32 rounding is left (the spec allows 1e-3,
        # the depth PNGs' mm rounding; the scene's depth comes from its float points, not depth_mm).
        assert f["raw_abs_rel"] < 1e-6 and f["depth_abs_rel"] < 1e-5, iid
        assert f["raw_delta1"] == 1.0 and f["depth_delta1"] == 1.0, iid
        assert abs(f["raw_scale_err"]) < 1e-6, iid
        assert f["focal_rel"] == 0.0 and f["pp_px"] == 0.0 and f["hfov_deg"] == 0.0, iid
        assert f["depth_coverage"] > 0.9, iid  # the filters drop edges and far points only
        assert f["chamfer_cam_m"] < 0.01, iid  # the filtered-away edge points, 5 cm voxels
    # KITTI's far points exceed the uint16 millimetre depth_mm (65.535 m): counted, not hidden
    assert frames["metric3d_kitti_nyu_demo/0000000050.png"]["depth_mm_beyond_range_px"] > 0


def test_ground_truth_gravity_on_sunrgbd(gt):
    r = evaluate(_cfg({**INPUT, "gravity": {"backend": "input", "column": "g_cam"}}), gt, frames=SUN)
    assert len(r["frames"]) == 4 and not r["failed"]
    for f in r["frames"]:
        assert f["gravity_deg"] < 0.01 and abs(f["gravity_roll_deg"]) < 0.01, f["image_id"]
        assert f["chamfer_world_m"] < 0.01, f["image_id"]
        # the floor found under the true gravity vs the data folder's own floor check
        assert abs(f["camera_height_err_m"]) < 0.06, f["image_id"]
        # frustum boxes of the 2D boxes vs the 3D labels: the rule is coarse, the frames are right
        assert f["n_boxes"] >= 2 and f["box_center_err_m"] < 1.0 and f["box_iou"] > 0.05, f["image_id"]


def test_relative_depth_calibrated_against_noisy_metric(gt):
    stages = {
        **INPUT,
        "metric_depth": NOISY_METRIC,
        "relative_depth": {
            "backend": "fake",
            "column": "depth",
            "options": {"kind": "scale_invariant_depth"},
        },
    }
    r = evaluate(_cfg(stages), gt, frames=MIXED, ablation=True)
    assert len(r["frames"]) == 4, r["failed"]
    for f in r["frames"]:
        assert f["raw_abs_rel"] > 0.05, f["image_id"]  # 10 % noise + 2 px blur
        # the relative map's shape is exact and its scale fitted: far below the metric map's error
        assert f["depth_abs_rel"] < 0.1 * f["raw_abs_rel"], f["image_id"]
        assert abs(f["calib_scale_err"]) < 0.01 and f["calib_method"] == "mean_ratio", f["image_id"]
    s = r["ablation"]["summary"]
    assert set(METHODS_FOR_KIND["scale_invariant_depth"]) <= s.keys() and "mean_ratio trim 0.1" in s
    raw_abs_rel = s["metric_only"]["abs_rel"]["mean"]
    for method, m in s.items():
        if method != "metric_only":
            assert m["abs_rel"]["n"] == 4 and m["abs_rel"]["mean"] < 0.5 * raw_abs_rel, method
        # the scale error is signed per frame: summarized as |error| and, apart, its signed bias
        per_frame = [f[method]["scale_err"] for f in r["ablation"]["per_frame"].values()]
        assert m["abs_scale_err"]["mean"] == pytest.approx(np.mean(np.abs(per_frame))), method
        assert m["scale_err_bias"]["mean"] == pytest.approx(np.mean(per_frame)), method
        assert "scale_err" not in m, method
    title, heads, rows = format_report(r)[1]
    assert "|scale err| mean" in heads and len(rows) == len(s)


def test_a_frame_whose_lift_fails_after_its_depths_is_still_in_the_ablation(gt, tmp_path):
    """The ablation scores the calibration, which needs no floor and no point count: a frame whose lift failed
    after its depths arrived was left out of it (QA). A frame whose depths never arrived still is."""
    stages = {
        **INPUT,
        "metric_depth": NOISY_METRIC,
        "relative_depth": {"backend": "fake", "column": "depth", "options": {"kind": "scale_invariant_depth"}},
    }
    rows, cats = load_gt_rows(gt)
    picked = [r for r in rows if r["image_id"] in MIXED[:2]]
    picked.append(dict(picked[0], image_id="x/no-depth", depth=str(tmp_path / "gone.png")))
    manifest, _ = write_manifest(picked, tmp_path, cats)
    r = evaluate(_cfg(stages, filters={"min_points": 10**9}), manifest, ablation=True)
    assert not r["frames"] and len(r["failed"]) == 3
    why = {f["image_id"]: f["error"] for f in r["failed"]}
    assert all(why[i].startswith("lift: only ") for i in MIXED[:2]), why
    assert sorted(r["ablation"]["per_frame"]) == sorted(MIXED[:2])  # not x/no-depth
    assert r["ablation"]["summary"]["mean_ratio"]["abs_rel"]["n"] == 2


def test_affine_disparity_needs_the_disparity_fit(gt):
    rel = {
        "backend": "fake",
        "column": "depth",
        "options": {"kind": "affine_invariant_disparity", "scale": 2.0, "shift": 0.1},
    }
    stages = {**INPUT, "metric_depth": NOISY_METRIC, "relative_depth": rel}
    with pytest.raises(ConfigError, match="disparity_scale_shift"):
        _cfg(stages, fusion={"method": "mean_ratio"})
    r = evaluate(_cfg(stages, fusion={"method": "disparity_scale_shift"}), gt, frames=MIXED[:2])
    assert len(r["frames"]) == 2, r["failed"]
    for f in r["frames"]:
        assert f["depth_abs_rel"] < 0.5 * f["raw_abs_rel"] and f["depth_delta1"] > 0.99, f["image_id"]


def test_ten_percent_wrong_focal_and_a_shifted_principal_point(gt, exact, tmp_path):
    rows, cats = load_gt_rows(gt)
    for row in rows:
        K = np.array(row["K"], dtype=np.float64)
        K[0, 0] *= 1.1
        K[1, 1] *= 1.1
        K[0, 2] += 12.0
        K[1, 2] -= 5.0
        row["K_wrong"] = K.tolist()
    manifest, _ = write_manifest(rows, tmp_path, cats)
    wrong = _cfg({**INPUT, "intrinsics": {"backend": "input", "column": "K_wrong"}})
    r = evaluate(wrong, manifest, frames=MIXED)
    base = _by_id(exact)
    assert len(r["frames"]) == 4, r["failed"]
    assert r["summary"]["abs_fx_rel"]["mean"] == pytest.approx(0.1, abs=1e-9) and r["summary"]["abs_fx_rel"]["n"] == 4
    for f in r["frames"]:
        assert f["focal_rel"] == pytest.approx(0.1, abs=1e-9) and f["hfov_deg"] < -3.0, f["image_id"]
        assert f["fx_rel"] == pytest.approx(0.1, abs=1e-9) and f["fy_rel"] == pytest.approx(0.1, abs=1e-9)
        assert f["pp_px"] == pytest.approx(13.0, abs=1e-9), f["image_id"]  # hypot(12, 5), a column of the table
        assert f["depth_abs_rel"] < 1e-5, f["image_id"]  # the depth is right, the rays are not
        assert f["chamfer_cam_m"] > 5 * base[f["image_id"]]["chamfer_cam_m"] + 0.02, f["image_id"]


def test_gravity_noise_and_metric_bias(gt):
    stages = {
        **INPUT,
        "metric_depth": {"backend": "fake", "column": "depth", "options": {"bias": 1.2}},
        "gravity": {"backend": "fake", "column": "g_cam", "options": {"noise_deg": 3.0}},
    }
    r = evaluate(_cfg(stages), gt, frames=SUN)
    assert len(r["frames"]) == 4, r["failed"]
    for f in r["frames"]:
        assert f["gravity_deg"] == pytest.approx(3.0, abs=1e-6), f["image_id"]
        assert f["raw_abs_rel"] == pytest.approx(0.2, abs=1e-3) and f["raw_delta1"] == 1.0, f["image_id"]
        assert f["raw_scale_err"] == pytest.approx(0.2, abs=1e-3), f["image_id"]
        assert f["depth_scale_err"] == pytest.approx(0.2, abs=1e-3), f["image_id"]
        assert f["chamfer_world_m"] > 0.3, f["image_id"]  # 20 % too deep at 2-4 m, and tilted
        # (the camera height moves too, but a 3° tilt alone shifts the floor found by ±0.1-0.2 m)


def test_eval_command_writes_strict_json(gt, tmp_path, capsys):
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(json.dumps({**UNUSED, "stages": INPUT}))
    out = tmp_path / "report.json"
    code = eval_command(cfg, gt, out, False, ["limit=1"], frames=["open3d_other_formats/*"])
    assert code == 0
    report = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert [f["image_id"] for f in report["frames"]] == ["open3d_other_formats/TUM"]
    assert "lift3d eval" in capsys.readouterr().out
    # ablation without a relative stage is a usage error
    assert eval_command(cfg, gt, None, True, [], frames=None) == 2
    # so is a column no frame has: every frame failed one by one, exit 1 (QA)
    capsys.readouterr()
    assert eval_command(cfg, gt, None, False, ["stages.intrinsics.column=KK"], frames=None) == 2
    assert "stages.intrinsics.column 'KK': none of the 15 rows of --gt" in capsys.readouterr().err


def test_eval_of_a_model_that_will_not_load_exits_1_as_run_does(gt, tmp_path, capsys, monkeypatch):
    """eval loads its stages in process: BackendUnavailable read as a config error (exit 2), where
    `lift3d run` exits 1 for the same config (QA)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # a hub id not in the cache fails at once
    cfg = tmp_path / "eval.yaml"
    stages = {**INPUT, "relative_depth": {"backend": "hf", "model": "lift3d-test/no-such-model"}}
    cfg.write_text(json.dumps({**UNUSED, "stages": stages}))
    assert eval_command(cfg, gt, None, False, ["limit=1"], frames=["open3d_other_formats/*"]) == 1
    assert capsys.readouterr().err.startswith("a model stage could not start: relative_depth")


def _write_csv(path, rows, cols):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        for r in rows:
            w.writerow({c: json.dumps(r[c]) if isinstance(r[c], list | dict) else r[c] for c in cols})


def test_csv_manifest_with_boxes_3d(gt, tmp_path):
    # CSV cells are text: boxes_3d (like K and g_cam) is decoded as JSON; a malformed cell fails its row.
    rows, cats = load_gt_rows(gt)
    rows = [r for r in rows if r["image_id"].startswith("mmdet3d_sunrgbd_tests/00000")][:2]
    assert len(rows) == 2 and all(r["boxes_3d"] for r in rows)
    cols = ["image_id", "image", "depth", "depth_scale", "K", "g_cam", "camera_height_m", "annotations", "boxes_3d"]
    rows[1] = {**rows[1], "boxes_3d": json.dumps(rows[1]["boxes_3d"])[:-5]}  # cut short: not JSON
    _write_csv(tmp_path / "gt.csv", rows, cols)
    (tmp_path / "categories.json").write_text(json.dumps({"categories": cats}))
    stages = {**INPUT, "gravity": {"backend": "input", "column": "g_cam"}}
    r = evaluate(_cfg(stages), tmp_path / "gt.csv")
    assert [f["image_id"] for f in r["frames"]] == [rows[0]["image_id"]], r["failed"]
    f = r["frames"][0]
    assert f["n_boxes"] == len(rows[0]["boxes_3d"]) and f["box_iou"] > 0.05
    assert [x["image_id"] for x in r["failed"]] == [rows[1]["image_id"]]
    assert "column `boxes_3d` is not valid JSON" in r["failed"][0]["error"]


@pytest.mark.parametrize("boxes", [{"annotation": 0}, ["not a box"], [{"annotation": "first", "corners_cam": []}]])
def test_malformed_boxes_3d_fails_its_frame(gt, tmp_path, boxes):
    rows, cats = load_gt_rows(gt)
    rows = [r for r in rows if r["image_id"] == "mmdet3d_sunrgbd_tests/000001"]
    rows[0]["boxes_3d"] = boxes
    manifest, _ = write_manifest(rows, tmp_path, cats)
    r = evaluate(_cfg({**INPUT, "gravity": {"backend": "input", "column": "g_cam"}}), manifest)
    assert not r["frames"] and len(r["failed"]) == 1
    assert r["failed"][0]["error"].startswith("eval: ground-truth") and "boxes_3d" in r["failed"][0]["error"]


def test_summary_reports_absolute_errors_not_signed_means(gt, tmp_path):
    # Focal 10 % too long on one frame and 10 % too short on the other: the errors must not cancel.
    rows, cats = load_gt_rows(gt)
    rows = [r for r in rows if r["image_id"] in ("mmdet3d_sunrgbd_tests/000001", "mmdet3d_sunrgbd_tests/000002")]
    for r, factor in zip(rows, (1.1, 0.9), strict=True):
        K = np.array(r["K"], dtype=np.float64)
        K[0, 0] *= factor
        K[1, 1] *= factor
        r["K_mod"] = K.tolist()
    manifest, _ = write_manifest(rows, tmp_path, cats)
    stages = {
        **INPUT,
        "intrinsics": {"backend": "input", "column": "K_mod"},
        "gravity": {"backend": "fake", "column": "g_cam", "options": {"noise_deg": 3.0}},
    }
    r = evaluate(_cfg(stages), manifest)
    assert len(r["frames"]) == 2, r["failed"]
    focal = sorted(f["focal_rel"] for f in r["frames"])  # per frame: still signed
    assert focal == pytest.approx([-0.1, 0.1], abs=1e-9)
    s = r["summary"]
    assert "focal_rel" not in s and "hfov_deg" not in s  # no signed mean under the error's own name
    assert s["abs_focal_rel"]["mean"] == pytest.approx(0.1, abs=1e-9)
    assert s["abs_focal_rel"]["median"] == pytest.approx(0.1, abs=1e-9) and s["abs_focal_rel"]["n"] == 2
    assert abs(s["focal_rel_bias"]["mean"]) < 1e-9
    hfov = [abs(f["hfov_deg"]) for f in r["frames"]]
    assert s["abs_hfov_deg"]["mean"] == pytest.approx(np.mean(hfov)) and s["abs_hfov_deg"]["mean"] > 4.0
    for k in ("vfov_deg", "gravity_roll_deg", "gravity_pitch_deg", "camera_height_err_m"):
        values = [abs(f[k]) for f in r["frames"]]
        assert s[f"abs_{k}"]["mean"] == pytest.approx(np.mean(values)), k
        assert s[f"{k}_bias"]["mean"] == pytest.approx(np.mean([f[k] for f in r["frames"]])), k
    assert s["gravity_deg"]["mean"] == pytest.approx(3.0, abs=1e-6)  # unsigned: as before
    table = {row[0]: row for row in format_report(r)[0][2]}
    col = format_report(r)[0][1].index("focal")
    assert table["mean |·|"][col] == "0.100" and table["bias (signed mean)"][col] in ("+0.000", "-0.000")
    assert table["frames (n)"][col] == "2"  # each column's mean is of this many frames


FRAME = "open3d_other_formats/TUM"


def _one_frame(gt, **changes) -> tuple[list[dict], list[dict]]:
    rows, cats = load_gt_rows(gt)
    rows = [dict(r, **changes) for r in rows if r["image_id"] in (FRAME, "open3d_other_formats/SUN")]
    assert len(rows) == 2
    return rows, cats


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"camera_height_m": "tall"}, "`camera_height_m` must be a finite number"),
        ({"camera_height_m": [1.2]}, "`camera_height_m` must be a finite number"),
        ({"camera_height_m": True}, "`camera_height_m` must be a finite number, got true"),
        ({"g_cam": [0, 1]}, "`g_cam` must be three finite numbers"),
        ({"g_cam": [0, 0, 0]}, "`g_cam` must be three finite numbers, not all 0"),
        ({"boxes_3d": [{"annotation": 7, "corners_cam": [[0, 0, 1]] * 8}]}, "annotation index 7 is not one of"),
    ],
)
def test_a_malformed_ground_truth_value_fails_its_frame_only(gt, tmp_path, changes, message):
    """QA: each of these ended the whole eval (exit 2 or a traceback) without naming the frame."""
    rows, cats = _one_frame(gt)
    rows[0].update(changes)
    manifest, _ = write_manifest(rows, tmp_path, cats)
    r = evaluate(_cfg(INPUT), manifest)
    assert [f["image_id"] for f in r["frames"]] == ["open3d_other_formats/SUN"]
    assert [f["image_id"] for f in r["failed"]] == [FRAME] and message in r["failed"][0]["error"], r["failed"]


def test_ground_truth_depth_without_a_valid_pixel_fails_the_frame(gt, tmp_path):
    rows, cats = _one_frame(gt)
    zero = tmp_path / "zero.png"
    import cv2

    cv2.imwrite(str(zero), np.zeros((480, 640), np.uint16))
    for row in rows:
        row["depth_metric"] = row["depth"]  # the lift still has depth: only the first frame's truth is empty
    rows[0]["depth"] = str(zero)
    manifest, _ = write_manifest(rows, tmp_path, cats)
    r = evaluate(_cfg({**INPUT, "metric_depth": {"backend": "input", "column": "depth_metric"}}), manifest)
    assert [f["image_id"] for f in r["failed"]] == [FRAME]
    assert "ground-truth depth has no valid pixel" in r["failed"][0]["error"]


def test_broken_rgbd_manifest_entries_fail_their_frames(gt, tmp_path):
    entries = json.loads(gt.read_text())
    root = gt.parent
    for e in entries:  # the entries' paths, absolute: the copy lives elsewhere
        for k in ("rgb", "depth", "labels"):
            if e.get(k):
                e[k] = str(root / e[k])
    sun = next(n for n, e in enumerate(entries) if e.get("labels") and e["source"] == "mmdet3d_sunrgbd_tests")
    entries[sun]["labels"] = str(tmp_path / "gone.txt")
    del entries[0]["source"]
    entries[1]["depth_scale"] = None
    (tmp_path / "rgbd_manifest.json").write_text(json.dumps(entries))
    rows, _ = load_gt_rows(tmp_path / "rgbd_manifest.json")
    bad = {r["image_id"]: r["error"] for r in rows if r.get("error")}
    assert len(rows) == len(entries) and len(bad) == 3
    assert bad["rgbd_manifest.json[0]"] == "ground truth: rgbd_manifest.json entry 0: no `source` field"
    assert "entry 1: TypeError" in bad[f"{entries[1]['source']}/{entries[1]['id']}"]
    assert "FileNotFoundError" in bad[f"mmdet3d_sunrgbd_tests/{entries[sun]['id']}"]
    r = evaluate(_cfg(INPUT), tmp_path / "rgbd_manifest.json", frames=["open3d_other_formats/*", "rgbd*"])
    assert [f["image_id"] for f in r["frames"]] == ["open3d_other_formats/SUN"]  # the third open3d frame
    assert len(r["failed"]) == 2  # entries 0 and 1; the broken SUN RGB-D frame is not selected


def test_a_degraded_depth_in_a_column_of_its_own_is_read_as_a_file(gt, tmp_path):
    """QA: any column but depth/depth_rel/depth_metric was never fetched ("source row has no
    'depth_x11' file"), in `lift3d run` as in eval; and a float .npy in metres took the row's
    depth_scale (meant for the depth PNG), so every frame lost all its points."""
    import cv2

    rows, cats = _one_frame(gt)
    for n, row in enumerate(rows):
        true = cv2.imread(row["depth"], cv2.IMREAD_UNCHANGED).astype(np.float32) / row["depth_scale"]
        np.save(tmp_path / f"d{n}.npy", true * 1.1)  # metres, 10 % too deep
        cv2.imwrite(str(tmp_path / f"d{n}.png"), np.round(true * 1.1 * row["depth_scale"]).astype(np.uint16))
        row["depth_x11"] = f"d{n}.npy"  # relative: to the manifest's folder, as `depth` is
        row["depth_x11png"] = f"d{n}.png"
    manifest, _ = write_manifest(rows, tmp_path, cats)
    for column in ("depth_x11", "depth_x11png"):
        cfg = _cfg({**INPUT, "metric_depth": {"backend": "input", "column": column}})
        r = evaluate(cfg, manifest)
        assert len(r["frames"]) == 2, (column, r["failed"])
        for f in r["frames"]:
            assert f["raw_scale_err"] == pytest.approx(0.1, abs=2e-3), (column, f["image_id"])
    rows[0]["depth_x11_scale"] = 0.001  # its own scale applies to a float map too: mm as metres × 1000
    manifest, _ = write_manifest(rows, tmp_path, cats)
    r = evaluate(_cfg({**INPUT, "metric_depth": {"backend": "input", "column": "depth_x11"}}), manifest)
    assert [f["image_id"] for f in r["failed"]] == [FRAME]


def test_eval_follows_the_configs_decode_downscale(gt):
    """QA: eval built DecodeStage() with its defaults, so decode.resize_above_pixels was ignored and
    eval scored scenes a run never writes. The truth follows the downscale as the depth inputs do."""
    full = evaluate(_cfg(INPUT), gt, frames=[FRAME, "mmdet3d_sunrgbd_tests/000001"])
    small_cfg = _cfg(INPUT, decode={"resize_above_pixels": 100_000})
    small = evaluate(small_cfg, gt, frames=[FRAME, "mmdet3d_sunrgbd_tests/000001"])
    assert len(small["frames"]) == 2, small["failed"]
    for a, b in zip(full["frames"], small["frames"], strict=True):
        assert b["width"] * b["height"] <= 100_000 < a["width"] * a["height"]
        assert b["n_points"] < a["n_points"] / 2
        assert b["depth_abs_rel"] < 1e-4 and abs(b["focal_rel"]) < 1e-9 and b["chamfer_cam_m"] < 0.01, b
    assert small["frames"][1]["box_iou"] == pytest.approx(full["frames"][1]["box_iou"], abs=0.05)


def test_eval_command_messages(gt, tmp_path, capsys):
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(json.dumps({**UNUSED, "stages": INPUT}))
    assert eval_command(cfg, tmp_path, None, False, []) == 2
    assert "is a folder; give the ground-truth manifest file" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{\n")
    assert eval_command(cfg, tmp_path / "bad.json", None, False, []) == 2
    assert f"--gt {tmp_path / 'bad.json'}: not valid JSON" in capsys.readouterr().err
    (tmp_path / "bad.jsonl").write_text("{\n")
    assert eval_command(cfg, tmp_path / "bad.jsonl", None, False, []) == 2
    assert capsys.readouterr().err.startswith("--gt: ")
    # a --json that could not be written is refused before the frames are evaluated
    (tmp_path / "afile").write_text("")
    assert eval_command(cfg, gt, tmp_path, False, []) == 2
    assert "is a folder; give the report's file name" in capsys.readouterr().err
    assert eval_command(cfg, gt, tmp_path / "afile" / "r.json", False, []) == 2
    assert "cannot create its folder" in capsys.readouterr().err
    assert eval_command(cfg, gt, "s3://b/r.json", False, []) == 2
    assert "--json s3://b/r.json: give a local file path" in capsys.readouterr().err
    if os.access("/dev/full", os.W_OK) and os.access("/dev", os.W_OK):  # root: the path passes the check
        # A write that fails after the evaluation (a full disk) leaves the report in the temp folder (QA).
        assert eval_command(cfg, gt, "/dev/full", False, [], frames=[FRAME]) == 2
        out = capsys.readouterr()
        assert FRAME in out.out and "--json /dev/full: the report could not be written there (OSError: " in out.err
        spare = Path(out.err.split("it is in ")[-1].strip())
        assert [f["image_id"] for f in json.loads(spare.read_text())["frames"]] == [FRAME]
        spare.unlink()
    # --frames matching nothing shows what the ids look like, one of each source (QA: `SUN*`, a folder's name)
    assert eval_command(cfg, gt, None, False, [], frames=["SUN*"]) == 2
    err = capsys.readouterr().err
    assert "matching ['SUN*'] (ids such as " in err and "open3d_other_formats/" in err
    assert "--frames globs match the whole id" in err


def test_ids_and_reasons_are_printed_as_written(gt, tmp_path, capsys):
    """QA: rich read `[...]` in ids and reasons as markup: `[fx, fy, cx, cy]` vanished from a reason,
    `photo [bold]v2` lost its tag, and an id `run[/x]` crashed the print before the JSON was written."""
    rows, cats = _one_frame(gt)
    rows[0]["image_id"] = "run[/x]"
    rows[1]["image_id"] = "scans/photo [bold]v2"
    rows[1]["K"] = [1, 2]
    manifest, _ = write_manifest(rows, tmp_path, cats)
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(json.dumps({**UNUSED, "stages": INPUT}))
    assert eval_command(cfg, manifest, tmp_path / "r.json", False, []) == 1
    out = capsys.readouterr().out
    assert "run[/x]" in out and "failed scans/photo [bold]v2: intrinsics: intrinsics must be [fx, fy, cx, cy]" in out
    assert json.loads((tmp_path / "r.json").read_text())["frames"][0]["image_id"] == "run[/x]"


def test_config_categories_are_read_from_their_own_path(gt, tmp_path):
    rows, _ = _one_frame(gt)
    manifest, _ = write_manifest(rows, tmp_path)  # no categories.json beside it
    (tmp_path / "cats.json").write_text("7")
    src = {"type": "manifest", "path": "unused.jsonl", "categories": str(tmp_path / "cats.json")}
    with pytest.raises(ValueError, match=r"source.categories of the config \(.*cats.json.*must be a list"):
        evaluate(load_config({**UNUSED, "source": src, "stages": INPUT}), manifest)
    src["categories"] = str(tmp_path / "none.json")
    with pytest.raises(ValueError, match="source.categories of the config .* cannot read it"):
        evaluate(load_config({**UNUSED, "source": src, "stages": INPUT}), manifest)


def test_raw_sensor_encodings_are_evaluated_and_as_ground_truth(gt, tmp_path):
    """QA: the raw SUN RGB-D (bit-shifted) and NYU v2 (disparity PGM) files of the shared data could not be
    pointed at: read as raw / scale they gave 21 m and 55 m medians, and a manifest of them as ground truth
    scored itself perfect. With `<column>_encoding` the raw files as input score ~0 against the decoded
    copies, and as ground truth (`depth_encoding`) they score the decoded copies ~0 too."""
    rows, cats = load_gt_rows(gt)
    by = {r["image_id"]: r for r in rows}
    folder = gt.parent / "open3d_other_formats"
    picked = []
    for image_id, raw, encoding, scale in (
        ("open3d_other_formats/SUN", "SUN_depth.png", "sun_bitshift", 1000),
        ("open3d_other_formats/NYU_raw", "NYU_depth.pgm", "nyu_disparity", None),
    ):
        row = dict(by[image_id], raw=str(folder / raw), raw_encoding=encoding, g_cam=[0.0, 1.0, 0.0])
        if scale:
            row["raw_scale"] = scale
        picked.append(row)
    manifest, _ = write_manifest(picked, tmp_path, cats)
    gravity = {"backend": "input", "column": "g_cam"}
    far = {"filters": {"far_m": 80.0}}
    cfg = _cfg({**INPUT, "metric_depth": {"backend": "input", "column": "raw"}, "gravity": gravity}, **far)
    r = evaluate(cfg, manifest)
    assert len(r["frames"]) == 2, r["failed"]
    for f in r["frames"]:
        assert f["raw_abs_rel"] < 2e-4, f  # the decoded copies are rounded to whole millimetres
    # The raw files as the ground truth, the decoded copies as the input.
    for row in picked:
        row["depth_mm"], row["depth"] = row["depth"], row.pop("raw")
        row["depth_mm_scale"] = 1000
        if "raw_scale" in row:
            row["depth_scale"] = row.pop("raw_scale")
        else:
            del row["depth_scale"]
        row["depth_encoding"] = row.pop("raw_encoding")
    manifest, _ = write_manifest(picked, tmp_path / "gt_raw", cats)
    cfg = _cfg({**INPUT, "metric_depth": {"backend": "input", "column": "depth_mm"}, "gravity": gravity}, **far)
    r = evaluate(cfg, manifest)
    assert len(r["frames"]) == 2, r["failed"]
    assert all(f["raw_abs_rel"] < 2e-4 for f in r["frames"]), r["frames"]
