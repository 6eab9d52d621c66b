"""Readers for the real RGB-D reference frames: moved to `pipeline.rgbd_readers` (the eval command
uses them too); re-exported here so tests keep importing `tests.rgbd_frames`."""

from pipeline.rgbd_readers import (  # noqa: F401
    ENV_VAR,
    Box3D,
    RGBDFrame,
    decode_nyu_disparity,
    decode_sun_depth_mm,
    decode_tum_depth,
    kitti_cam2_offset,
    kitti_velo_to_rect,
    load_frame,
    load_manifest,
    manifest_entry,
    read_depth_png,
    read_kitti_boxes,
    read_kitti_velodyne,
    read_nyu_raw_pgm,
    read_rgb,
    read_sunrgbd_boxes,
    read_sunrgbd_calib,
    read_sunrgbd_points,
    read_uint16_png,
    shared_data_root,
    sunrgbd_g_cam,
    sunrgbd_K_opencv,
    sunrgbd_upright_from_cam,
)


def shared_data_or_skip():
    """The shared reference data's root; skips the calling test when it is absent."""
    import pytest

    r = shared_data_root()
    if r is None:
        pytest.skip(f"shared reference data not found (set ${ENV_VAR} or place it at ../shared/data)")
    return r
