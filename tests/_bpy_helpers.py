"""Shared pieces of the bpy tests: registering the extension and tiny captures on disk."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")


@pytest.fixture(scope="module")
def addon():
    """The extension registered in this bpy session (as an installed one would be)."""
    import elastic_mesh_capture as pkg

    bpy.ops.wm.read_homefile(use_empty=True)
    pkg.register()
    yield pkg
    pkg.unregister()


@pytest.fixture
def empty_scene(addon):
    """An empty file (no objects, collections, images) for one test."""
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy.context.scene


def rotation(rvec) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def small_rig(n=3, width=16, height=12):
    """``n`` cameras on a ring of radius 4 looking at the origin, distinct intrinsics."""
    from elastic_mesh_capture.core.capture import Camera, Rig

    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        C = np.array([4 * np.cos(a), 4 * np.sin(a), 1.0])
        z = -C / np.linalg.norm(C)
        x = np.cross(z, [0, 0, 1.0]); x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        K = [[20.0 + i, 0.3 * i, width / 2 - 0.3 + i * 0.1], [0, 22.0 + 2 * i, height / 2 + 0.2], [0, 0, 1]]
        cams.append(Camera(f"cam{i}", width, height, K, [0.01 * i, 0, 0, 0], R, -R @ C))
    return Rig(cams)


def write_capture(root: Path, rig=None, frames=(1, 2, 3), still=False, masks=True, fps=None):
    """A capture folder: calibration.yaml, images/{camera}/{frame:04d}.png (or a still per
    camera), masks like images, capture.json. Returns (root, rig)."""
    import cv2
    from elastic_mesh_capture.core.calibration.opencv import write_opencv

    rig = rig or small_rig()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    write_opencv(rig, root / "calibration.yaml")
    for cam in rig:
        for kind in ("images", "masks") if masks else ("images",):
            d = root / kind / cam.name
            d.mkdir(parents=True, exist_ok=True)
            for f in ([0] if still else frames):
                img = np.full((cam.height, cam.width, 3), (f * 40) % 256, np.uint8)
                cv2.imwrite(str(d / ("still.png" if still else f"{f:04d}.png")), img)
    spec = {"calibration": "calibration.yaml",
            "images": "images/{camera}/still.png" if still else "images/{camera}/{frame:04d}.png"}
    if masks:
        spec["masks"] = spec["images"].replace("images/", "masks/")
    if fps is not None:
        spec["fps"] = fps
    (root / "capture.json").write_text(json.dumps(spec))
    return root, rig


def data_counts() -> dict:
    """How many of each datablock kind bpy.data holds."""
    return {k: len(getattr(bpy.data, k)) for k in
            ("objects", "cameras", "collections", "images", "movieclips", "meshes")}
