"""A synthetic track for the Blender-side tests: an icosphere deforming over a few frames, and a
fresh bpy scene with a capture root (rotated, translated, so that coordinate spaces matter)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from elastic_mesh_capture.core.mesh import icosphere


def deforming_sphere(frames=range(1, 9), subdivisions=2, height=1.7):
    """Track-like namespace: ``faces`` (m, 3) int32, ``vertices`` (T, n, 3) float32, ``frames``.

    A sphere of diameter ``height`` standing on z = 0 of calibration coordinates, squashed and
    swaying differently per frame (every vertex moves every frame)."""
    V0, F = icosphere(subdivisions, radius=height / 2)
    frames = np.asarray(list(frames), dtype=np.int32)
    out = []
    for f in frames:
        s = 0.15 * np.sin(0.9 * f)
        V = V0 * np.array([1 + s, 1 - 0.5 * s, 1 + 0.3 * np.cos(1.3 * f)])
        V = V + np.array([0.05 * f, -0.02 * f, height / 2])
        V[:, 0] += 0.1 * np.sin(2.0 * V[:, 2] + f)
        out.append(V)
    return SimpleNamespace(faces=np.asarray(F, np.int32), vertices=np.asarray(out, np.float32),
                           frames=frames, height=height)


def fresh_scene():
    """Empty factory scene; returns (bpy, scene, root) with a rotated and moved capture root."""
    import bpy
    from mathutils import Euler, Matrix

    from elastic_mesh_capture.addon import cameras

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    root = cameras.create_capture_root(scene.collection, "Capture")
    root.matrix_world = (Matrix.Translation((0.3, -1.2, 0.5))
                         @ Euler((1.1, -0.4, 0.7)).to_matrix().to_4x4())
    return bpy, scene, root


def evaluated_positions(bpy, obj, frame, space="local"):
    """Positions (n, 3) float64 of ``obj``'s evaluated mesh at scene ``frame``."""
    scene = bpy.context.scene
    scene.frame_set(frame)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
    finally:
        ev.to_mesh_clear()
    co = co.reshape(-1, 3).astype(np.float64)
    if space == "world":
        M = np.array(ev.matrix_world)
        co = co @ M[:3, :3].T + M[:3, 3]
    return co
