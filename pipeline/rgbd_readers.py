"""Readers for the real RGB-D reference frames in the shared data folder (`../shared/data`).

Each frame comes back as RGB, planar depth in metres, K in OpenCV 0-based pixels and, where the
dataset has it, gravity in the OpenCV camera frame (`g_cam`, pointing down). The raw encodings
(TUM /5000, SUN RGB-D's 3-bit circular shift, NYU v2 raw disparity), the SUN RGB-D / KITTI
calibration conventions and their 3D box labels are decoded here, once, so the tests
(tests/rgbd_frames.py re-exports this module) and `lift3d eval` share them.
Folder notes: each dataset's SOURCE.txt and the folder's README.md.

No pytest here: callers decide what a missing folder means (tests skip, eval reports).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from operators.backends.input import nyu_disparity_m, sun_depth_mm

ENV_VAR = "LIFT3D_SHARED_DATA"

# OpenCV camera (x right, y down, z forward) -> SUN RGB-D "depth" axes (x right, y forward, z up),
# the frame its toolbox (read3dPoints.m) builds [x, z, -y] in before applying Rtilt.
_CV_TO_SUN = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def shared_data_root() -> Path | None:
    """The shared data folder ($LIFT3D_SHARED_DATA, else `<repo>/../shared/data`), or None if absent."""
    env = os.environ.get(ENV_VAR)
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return root if (root / "rgbd_manifest.json").is_file() else None


@dataclass(frozen=True)
class RGBDFrame:
    """One real RGB-D frame.

    rgb: (H, W, 3) uint8 RGB. depth_m: (H, W) float32 planar (z) depth in metres, 0 = invalid.
    K: (3, 3) float64 in OpenCV 0-based pixels of this image. g_cam: (3,) unit gravity (down) in
    the OpenCV camera frame, or None when the dataset has none. entry: the manifest entry.
    """

    source: str
    frame_id: str
    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    g_cam: np.ndarray | None
    entry: dict

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a depth."""
        return self.depth_m > 0


def load_manifest(root: Path) -> list[dict]:
    """The entries of `rgbd_manifest.json` (paths in them are relative to `root`)."""
    return json.loads((Path(root) / "rgbd_manifest.json").read_text())


def manifest_entry(root: Path, source: str, frame_id: str) -> dict:
    """The manifest entry of one frame; KeyError naming it when absent."""
    for e in load_manifest(root):
        if e["source"] == source and e["id"] == frame_id:
            return e
    raise KeyError(f"no frame {source}/{frame_id} in {Path(root) / 'rgbd_manifest.json'}")


NYU_TOOLBOX_K = (
    (518.8579, 519.46961, 325.58245, 253.73617),  # the RGB camera's (camera_params.m: fx_rgb, fy_rgb, cx_rgb, cy_rgb)
    (582.62448, 582.69103, 313.04476, 238.4439),  # the depth camera's (fx_d, fy_d, cx_d, cy_d)
)
"""NYU Depth v2's intrinsics as its toolbox states them, in MATLAB's 1-based pixels: rgb_plane2rgb_world.m
back-projects `meshgrid(1:640, 1:480) - cx_rgb`. lift3d's K is 0-based (docs/conventions.md), so a K of these
values is read with cx, cy minus 1 (QA: a 1.4 px principal-point floor for any intrinsics model evaluated on
the NYU frames; the shared SUN RGB-D rows were converted so already, their K_note says)."""


def zero_based_K(K: np.ndarray) -> np.ndarray:
    """K with the principal point of NYU's 1-based toolbox intrinsics moved to 0-based pixels (NYU_TOOLBOX_K)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if any(np.allclose((fx, fy, cx, cy), k, rtol=0, atol=1e-3) for k in NYU_TOOLBOX_K):
        K = K.copy()
        K[0, 2] -= 1.0
        K[1, 2] -= 1.0
    return K


def load_frame(root: Path, source: str, frame_id: str, k_key: str = "K") -> RGBDFrame:
    """Load one manifest frame. k_key picks the intrinsics entry ("K", or "K_alt" where present)."""
    e = manifest_entry(root, source, frame_id)
    root = Path(root)
    rgb = read_rgb(root / e["rgb"])
    depth = read_depth_png(root / e["depth"], float(e["depth_scale"]))
    if rgb.shape[:2] != depth.shape:
        raise ValueError(f"{source}/{frame_id}: rgb {rgb.shape[:2]} and depth {depth.shape} differ")
    g = e.get("gravity_cam_ydown")
    return RGBDFrame(
        source=source,
        frame_id=frame_id,
        rgb=rgb,
        depth_m=depth,
        K=zero_based_K(np.asarray(e[k_key], dtype=np.float64)),
        g_cam=None if g is None else np.asarray(g, dtype=np.float64) / np.linalg.norm(g),
        entry=e,
    )


# ---------------------------------------------------------------------------------------------
# Images and depth encodings


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a JPEG/PNG/PPM file."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_uint16_png(path: Path) -> np.ndarray:
    """(H, W) uint16 raw values of a 16-bit single-channel PNG."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FileNotFoundError(f"cannot read depth image {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}")
    return raw


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """(H, W) float32 metres = raw / scale, 0 = invalid (e.g. scale 1000 for mm, 256 for KITTI)."""
    return (read_uint16_png(path).astype(np.float32) / np.float32(scale)).astype(np.float32)


def decode_tum_depth(raw: np.ndarray) -> np.ndarray:
    """TUM RGB-D depth PNG: metres = raw / 5000, 0 = invalid. (H, W) uint16 -> float32."""
    return (np.asarray(raw, dtype=np.float32) / np.float32(5000.0)).astype(np.float32)


decode_sun_depth_mm = sun_depth_mm  # SUN RGB-D depth PNG -> uint16 mm: the input backend's `sun_bitshift` rule


def read_nyu_raw_pgm(path: Path) -> np.ndarray:
    """(H, W) uint16 raw Kinect disparity of a NYU v2 raw `.pgm`.

    The header says binary PGM (big-endian by the format) but the payload is little-endian.
    """
    data = Path(path).read_bytes()
    fields, pos = [], 0
    while len(fields) < 4:  # magic, width, height, maxval, separated by whitespace
        while data[pos : pos + 1].isspace():
            pos += 1
        start = pos
        while not data[pos : pos + 1].isspace():
            pos += 1
        fields.append(data[start:pos])
    if fields[0] != b"P5" or int(fields[3]) != 65535:
        raise ValueError(f"{path}: not a 16-bit binary PGM (header {fields})")
    w, h = int(fields[1]), int(fields[2])
    payload = data[pos + 1 :]  # exactly one whitespace byte ends the header
    if len(payload) != 2 * w * h:
        raise ValueError(f"{path}: payload is {len(payload)} bytes, expected {2 * w * h}")
    return np.frombuffer(payload, dtype="<u2").reshape(h, w).copy()


decode_nyu_disparity = nyu_disparity_m  # NYU v2 raw disparity -> metres: the input backend's `nyu_disparity` rule


# ---------------------------------------------------------------------------------------------
# SUN RGB-D (VoteNet / mmdet3d extraction: calib/N.txt, depth/N.mat)


def read_sunrgbd_calib(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(Rtilt (3, 3), K_matlab (3, 3)) from a calib/N.txt: two lines of 9 numbers, column-major.

    K_matlab is in MATLAB 1-based pixels (cx 365 on a 730-wide image); see `sunrgbd_K_opencv`.
    """
    lines = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    if len(lines) < 2 or len(lines[0]) != 9 or len(lines[1]) != 9:
        raise ValueError(f"{path}: expected two lines of 9 numbers (Rtilt, K)")
    Rtilt = np.array(lines[0], dtype=np.float64).reshape(3, 3, order="F")
    K = np.array(lines[1], dtype=np.float64).reshape(3, 3, order="F")
    return Rtilt, K


def sunrgbd_K_opencv(K_matlab: np.ndarray) -> np.ndarray:
    """K in OpenCV 0-based pixels from the toolbox's 1-based K (it back-projects u = 1..W): cx, cy − 1."""
    K = np.array(K_matlab, dtype=np.float64)
    K[0, 2] -= 1.0
    K[1, 2] -= 1.0
    return K


def sunrgbd_upright_from_cam(Rtilt: np.ndarray) -> np.ndarray:
    """M (3, 3) with P_upright = M · P_cam: OpenCV camera -> SUN RGB-D upright (x right, y fwd, z up).

    The toolbox maps a camera point to [x, z, −y] and then applies Rtilt (read3dPoints.m).
    """
    return np.asarray(Rtilt, dtype=np.float64) @ _CV_TO_SUN


def sunrgbd_g_cam(Rtilt: np.ndarray) -> np.ndarray:
    """(3,) unit gravity (down) in the OpenCV camera frame: upright gravity (0, 0, −1) taken back by M."""
    g = sunrgbd_upright_from_cam(Rtilt).T @ np.array([0.0, 0.0, -1.0])
    return g / np.linalg.norm(g)


def read_sunrgbd_points(path: Path) -> np.ndarray:
    """(N, 6) float64 (x, y, z upright metres, r, g, b in [0, 1]) from a depth/N.mat ('instance')."""
    from scipy.io import loadmat

    pts = loadmat(str(path))["instance"]
    if pts.ndim != 2 or pts.shape[1] != 6:
        raise ValueError(f"{path}: 'instance' has shape {pts.shape}, expected (N, 6)")
    return np.asarray(pts, dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# KITTI (mmdet3d demo frame 000008)


def read_kitti_velodyne(path: Path) -> np.ndarray:
    """(N, 4) float32 Velodyne points (x fwd, y left, z up, metres; reflectance) from a .bin."""
    return np.fromfile(str(path), dtype=np.float32).reshape(-1, 4)


def kitti_velo_to_rect(velo_xyz: np.ndarray, calib: dict) -> np.ndarray:
    """(N, 3) float64 points in the rectified cam0 frame: R0_rect · Tr_velo_to_cam · [x; 1].

    calib: the derived calib JSON (4×4 `R0_rect`, `Tr_velo_to_cam`). Pixels follow from P2 · [X; 1].
    """
    T = np.asarray(calib["R0_rect"], dtype=np.float64) @ np.asarray(calib["Tr_velo_to_cam"], dtype=np.float64)
    p = np.asarray(velo_xyz, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class Box3D:
    """One ground-truth 3D box with its 2D box.

    category: class name. bbox_xywh: the 2D box as COCO [x, y, w, h] (0-based pixel edges).
    corners_cam: (8, 3) float64 corners in the OpenCV camera frame of the image, metres.
    """

    category: str
    bbox_xywh: tuple[float, float, float, float]
    corners_cam: np.ndarray

    @property
    def center_cam(self) -> np.ndarray:
        """(3,) box centre in the camera frame (the mean of the corners), metres."""
        return self.corners_cam.mean(axis=0)


def _box_corners(center: np.ndarray, axes: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the box centre + Σ ±half_k · axes[k] (axes: (3, 3), one unit axis a row)."""
    signs = np.array([[sx, sy, sz] for sz in (1, -1) for sy in (1, -1) for sx in (1, -1)], dtype=np.float64)
    return np.asarray(center, dtype=np.float64) + (signs * np.asarray(half, dtype=np.float64)) @ axes


def read_sunrgbd_boxes(label_path: Path, Rtilt: np.ndarray) -> list[Box3D]:
    """3D boxes of a SUN RGB-D label/N.txt (VoteNet extraction), in the OpenCV camera frame.

    Each line: class, 2D box xmin ymin w h (MATLAB 1-based pixels), centroid (upright x, y, z),
    half sizes w l h, heading vector (ox, oy). The box's `l` half-length lies along the heading
    (ox, oy, 0) and `w` across it, `h` along upright z (VoteNet's sunrgbd_utils:
    compute_box_3d(centroid, (l, w, h), heading) with heading = −atan2(oy, ox), R = rotz(−heading)).
    Upright corners are taken to the camera by Mᵀ (M = sunrgbd_upright_from_cam(Rtilt), a rotation).
    """
    M = sunrgbd_upright_from_cam(Rtilt)
    boxes = []
    for line in Path(label_path).read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if len(f) != 13:
            raise ValueError(f"{label_path}: expected 13 fields per line, got {len(f)}: {line!r}")
        name, v = f[0], np.array(f[1:], dtype=np.float64)
        xmin, ymin, w2d, h2d = v[0:4]
        centroid, (hw, hl, hh), (ox, oy) = v[4:7], v[7:10], v[10:12]
        a = np.arctan2(oy, ox)
        axes = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        corners_up = _box_corners(centroid, axes, np.array([hl, hw, hh]))
        bbox = (float(xmin - 1.0), float(ymin - 1.0), float(w2d), float(h2d))
        boxes.append(Box3D(name, bbox, corners_up @ M))
    return boxes


def kitti_cam2_offset(calib: dict) -> np.ndarray:
    """(3,) t with X_cam2 = X_rect + t: P2 = K · [I | t] (the left colour camera's baseline, ~6 cm)."""
    P2 = np.asarray(calib["P2"], dtype=np.float64)[:3]
    return np.linalg.solve(P2[:, :3], P2[:, 3])


KITTI_CLASSES = ("Pedestrian", "Cyclist", "Car")
"""mmdet3d's KITTI label order (KittiDataset.METAINFO['classes']): label k is KITTI_CLASSES[k]."""


def read_kitti_boxes(calib: dict) -> list[Box3D]:
    """3D boxes of the derived KITTI calib+labels JSON (mmdet3d instances), in the cam2 frame.

    `bbox_3d_cam` = (x, y, z, l, h, w, ry) in the rectified cam0 frame with (x, y, z) the centre of
    the box's BOTTOM face (KITTI labels; y points down), ry the rotation about camera y. Instances
    with label −1 (DontCare) are skipped. `bbox_xyxy` is a 0-based pixel box. The category is the
    class name (KITTI_CLASSES; a label beyond them stays its number).
    """
    t = kitti_cam2_offset(calib)
    boxes = []
    for inst in calib.get("instances", []):
        if int(inst.get("label", -1)) < 0:
            continue
        x, y, z, ln, h, w, ry = (float(v) for v in inst["bbox_3d_cam"])
        c, s = np.cos(ry), np.sin(ry)
        axes = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # rows: the box's l, h, w axes
        corners = _box_corners(np.array([x, y - h / 2.0, z]) + t, axes, np.array([ln / 2, h / 2, w / 2]))
        x0, y0, x1, y1 = (float(v) for v in inst["bbox_xyxy"])
        label = int(inst["label"])
        name = KITTI_CLASSES[label] if label < len(KITTI_CLASSES) else str(label)
        boxes.append(Box3D(name, (x0, y0, x1 - x0, y1 - y0), corners))
    return boxes
