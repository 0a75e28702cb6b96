"""OpenCV <-> Blender camera numbers, without Blender (the bpy-side check is test_scene_cameras)."""
import cv2
import numpy as np
import pytest

from elastic_mesh_capture.addon.camera_math import (blender_to_intrinsics, matrix_world_to_pose,
                                                    opencv_to_blender, pose_to_matrix_world)
from elastic_mesh_capture.core.capture import Camera


@pytest.mark.parametrize("fx,fy,cx,cy,W,H", [
    (900.0, 900.0, 511.5, 383.5, 1024, 768),
    (812.0, 799.0, 300.2, 260.7, 640, 480),
    (700.0, 760.0, 250.0, 410.0, 480, 640),
])
def test_intrinsics_round_trip(fx, fy, cx, cy, W, H):
    cam = Camera("c", W, H, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    p = opencv_to_blender(cam)
    assert p.pixel_aspect_x >= 1 and p.pixel_aspect_y >= 1
    K, size = blender_to_intrinsics(p.lens, p.sensor_width, p.sensor_height, p.sensor_fit,
                                    p.shift_x, p.shift_y, p.resolution_x, p.resolution_y,
                                    p.pixel_aspect_x, p.pixel_aspect_y)
    assert size == (W, H)
    np.testing.assert_allclose(K, cam.K, atol=1e-9)
    # the same camera described with a vertical sensor fit gives the same K
    ycor = p.pixel_aspect_y / p.pixel_aspect_x
    lens_v = cam.fx * p.sensor_height / (ycor * H)
    K2, _ = blender_to_intrinsics(lens_v, p.sensor_width, p.sensor_height, "VERTICAL",
                                  p.shift_x * W / (ycor * H), p.shift_y * W / (ycor * H), W, H,
                                  p.pixel_aspect_x, p.pixel_aspect_y)
    np.testing.assert_allclose(K2, cam.K, atol=1e-9)


def test_centred_principal_point_means_zero_shift():
    cam = Camera("c", 640, 480, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    p = opencv_to_blender(cam)
    assert abs(p.shift_x) < 1e-15 and abs(p.shift_y) < 1e-15


def test_pose_round_trip_and_axes():
    R, _ = cv2.Rodrigues(np.array([0.3, -1.1, 0.4]))
    t = np.array([0.5, -0.3, 6.0])
    M = pose_to_matrix_world(R, t)
    R2, t2 = matrix_world_to_pose(M)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    # Blender cameras look down their local -Z: that is OpenCV's +Z (optical axis) in world.
    np.testing.assert_allclose(-M[:3, 2], R[2], atol=1e-12)
    # and Blender's local +Y (up) is OpenCV's -Y (image rows grow downwards)
    np.testing.assert_allclose(M[:3, 1], -R[1], atol=1e-12)
    # scale on the object is ignored, as Blender does
    M2 = M.copy()
    M2[:3, :3] *= 3.0
    R3, t3 = matrix_world_to_pose(M2)
    np.testing.assert_allclose(R3, R, atol=1e-12)


def test_dropped_parts_are_reported():
    cam = Camera("c", 64, 48, [[50, 0.8, 31.5], [0, 50, 23.5], [0, 0, 1]], dist=[-0.1, 0.01])
    p = opencv_to_blender(cam)
    assert any("skew" in d for d in p.dropped) and any("distortion" in d for d in p.dropped)
