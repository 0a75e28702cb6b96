"""A tiny synthetic capture on disk for the Blender workflow tests: a few small cameras looking
at a textured sphere that moves from frame to frame, ray cast in numpy.

``write_tiny_capture(root)`` writes ``calibration.yaml`` (OpenCV YAML), ``images/{camera}/
{frame:04d}.png``, ``masks/{camera}/{frame:04d}.png`` and ``capture.json``; the whole thing is
a few hundred kilobytes and takes well under a second.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from _sphere_scene import ring_cameras, texture

RADIUS = 0.8


def sphere_center(frame: int) -> np.ndarray:
    """Centre of the sphere at ``frame`` (it drifts along x and bobs along z)."""
    return np.array([0.03 * frame, 0.0, 0.02 * np.sin(frame)])


def render(camera, center, radius=RADIUS):
    """(H, W, 3) uint8 RGB image and (H, W) bool mask of the textured sphere at ``center``."""
    H, W = camera.height, camera.width
    ys, xs = np.mgrid[0:H, 0:W]
    d = camera.ray_directions(np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    o = camera.center - center
    b = d @ o
    disc = b * b - (o @ o - radius * radius)
    hit = disc > 0
    s = -b[hit] - np.sqrt(disc[hit])
    img = np.full((H * W, 3), 0.1)
    img[hit] = texture(o + s[:, None] * d[hit])   # texture moves with the sphere
    return (img.reshape(H, W, 3) * 255).round().astype(np.uint8), hit.reshape(H, W)


def write_tiny_capture(root, frames=(0, 1, 2, 3), n_cams=6, width=96, height=72, masks=True):
    """Write the capture folder; returns ``(root, cameras)``."""
    import cv2

    from elastic_mesh_capture.core.calibration.opencv import write_opencv
    from elastic_mesh_capture.core.capture import Rig

    root = Path(root)
    cams = ring_cameras(n_cams, distance=4.0, width=width, height=height)
    root.mkdir(parents=True, exist_ok=True)
    write_opencv(Rig(cams), root / "calibration.yaml")
    for cam in cams:
        (root / "images" / cam.name).mkdir(parents=True, exist_ok=True)
        (root / "masks" / cam.name).mkdir(parents=True, exist_ok=True)
        for f in frames:
            img, mask = render(cam, sphere_center(f))
            cv2.imwrite(str(root / "images" / cam.name / f"{f:04d}.png"), img[..., ::-1])
            cv2.imwrite(str(root / "masks" / cam.name / f"{f:04d}.png"), mask.astype(np.uint8) * 255)
    spec = {"calibration": "calibration.yaml", "images": "images/{camera}/{frame:04d}.png",
            "frames": [int(frames[0]), int(frames[-1])], "fps": 24}
    if masks:
        spec["masks"] = "masks/{camera}/{frame:04d}.png"
    (root / "capture.json").write_text(json.dumps(spec))
    return root, cams
