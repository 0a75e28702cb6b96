"""Imported cameras are exact: Blender's own projection agrees with core's cameras, and a
Cycles render of small spheres puts them where core's projection says.

Precision notes (measured, and why the tolerances are what they are):

* Blender holds lens, shift and transforms as 32-bit floats. Decoding the camera's stored
  settings (lens, sensor, shift, resolution, pixel aspect) in float64 recovers core's K to
  < 1e-6 (fx, fy relative; cx, cy absolute px): the float32 rounding of ``shift`` is about
  ``|shift| * 2^-24 * W`` px, < 1e-6 px for these cameras.
* Blender's projection matrix (``Object.calc_matrix_camera``) is computed *in* float32
  (``BKE_camera_params_compute_viewplane``: pixel-corner offsets like ``-W/2 + shift*W`` are
  summed in single precision), so cx, cy read from it carry ~|W/2| * 2^-24 ~ 3e-5 px of
  rounding; they are checked to ``2^-21 * max(W, H)`` (~5e-4 px at 1024 px), fx, fy to 1e-6
  relative.
* Skew is excluded: Blender cameras have none (it is kept as a custom property and
  exported; see addon/cameras.py). Distortion likewise.
* Pose: Blender objects hold pure rotations; calibration files' R are orthonormal only to
  their printed precision (dome-lkB: up to 1e-5). The camera gets the nearest rotation, and
  the pose is compared with core's ``pose_to_matrix_world`` of that rotation: rotation part
  to 1e-6, translation to 1e-6 relative to the camera's distance from the origin (float32).
  The exact R is what export writes back (test_blender_import).
"""
from __future__ import annotations

import numpy as np
import pytest

from _bpy_helpers import addon, bpy, empty_scene, rotation, write_capture  # noqa: F401
from conftest import shared_data

pytestmark = pytest.mark.blender


def _blender_intrinsics(obj, depsgraph):
    """fx, fy, cx, cy (OpenCV pixel centres) from Blender's own projection matrix."""
    W, H = (int(v) for v in obj["emc_size"])
    ax, ay = (float(v) for v in obj["emc_pixel_aspect"])
    P = np.array(obj.calc_matrix_camera(depsgraph, x=W, y=H, scale_x=ax, scale_y=ay), dtype=np.float64)
    # A Blender camera-space point (x, y, z), z < 0, lands at NDC (P00 x + P02 z) / -z, etc.
    # With OpenCV camera coords (x, -y, -z): ndc_x = P00 X/Z - P02, ndc_y = -P11 Y/Z - P12.
    # NDC -1..1 spans pixel *corners* 0..W (rows from the top: v = (1 - ndc_y) H / 2); OpenCV
    # pixel centres sit half a pixel in, so cx = corner - 0.5.
    assert P[3, 2] == -1 and P[0, 1] == P[1, 0] == 0
    fx, fy = P[0, 0] * W / 2, P[1, 1] * H / 2
    cx = (1 - P[0, 2]) * W / 2 - 0.5
    cy = (1 + P[1, 2]) * H / 2 - 0.5
    return np.array([fx, fy, cx, cy]), (W, H)


def _check_rig(scene, rig, objs, root):
    from elastic_mesh_capture.addon.camera_math import blender_to_intrinsics, pose_to_matrix_world
    from elastic_mesh_capture.addon.cameras import nearest_rotation

    dg = bpy.context.evaluated_depsgraph_get()
    worst = dict(f_rel=0.0, c_px=0.0, f_rel_props=0.0, c_px_props=0.0, R=0.0, t_rel=0.0)
    root_inv = np.linalg.inv(np.array(root.matrix_world, dtype=np.float64))
    for cam in rig:
        obj = next(o for o in objs if o["emc_camera"] == cam.name)
        (fx, fy, cx, cy), (W, H) = _blender_intrinsics(obj, dg)
        assert (W, H) == (cam.width, cam.height)
        worst["f_rel"] = max(worst["f_rel"], abs(fx / cam.fx - 1), abs(fy / cam.fy - 1))
        worst["c_px"] = max(worst["c_px"], abs(cx - cam.cx), abs(cy - cam.cy))
        d = obj.data
        K, size = blender_to_intrinsics(d.lens, d.sensor_width, d.sensor_height, d.sensor_fit,
                                        d.shift_x, d.shift_y, W, H, *obj["emc_pixel_aspect"])
        worst["f_rel_props"] = max(worst["f_rel_props"], abs(K[0, 0] / cam.fx - 1), abs(K[1, 1] / cam.fy - 1))
        worst["c_px_props"] = max(worst["c_px_props"], abs(K[0, 2] - cam.cx), abs(K[1, 2] - cam.cy))
        M = root_inv @ np.array(obj.matrix_world, dtype=np.float64)
        want = pose_to_matrix_world(nearest_rotation(cam.R), cam.t)
        worst["R"] = max(worst["R"], np.abs(M[:3, :3] - want[:3, :3]).max())
        worst["t_rel"] = max(worst["t_rel"], np.abs(M[:3, 3] - want[:3, 3]).max()
                             / max(1.0, np.linalg.norm(want[:3, 3])))
    print("max discrepancies:", {k: f"{v:.2e}" for k, v in worst.items()})
    W = max(max(c.width, c.height) for c in rig)
    assert worst["f_rel"] < 1e-6 and worst["f_rel_props"] < 1e-6
    assert worst["c_px_props"] < 1e-6
    assert worst["c_px"] < 2.0 ** -21 * W
    assert worst["R"] < 1e-6 and worst["t_rel"] < 1e-6
    return worst


def _import(scene, path, **kw):
    from elastic_mesh_capture.addon import scene as emc_scene

    cap = emc_scene.load_capture_input(path, **kw)
    return cap, emc_scene.import_capture(scene, cap)


def test_dome_lkB_cameras_agree_with_core(empty_scene):
    d = shared_data("dome-lkB")
    cap, res = _import(empty_scene, d / "CalibParamsB.txt", images="images/lkB_{camera:05d}.png",
                       camera_offset=1)
    assert len(res.cameras) == 20
    _check_rig(empty_scene, cap.rig, res.cameras, res.root)
    from elastic_mesh_capture.addon.cameras import nearest_rotation
    # the rotation Blender holds differs from the file's R only by the file's rounding
    assert max(np.abs(nearest_rotation(c.R) - c.R).max() for c in cap.rig) < 2e-5


def test_middlebury_dino_cameras_agree_with_core(empty_scene):
    d = shared_data("middlebury", "dinoSparseRing")
    cap, res = _import(empty_scene, d / "dinoSR_par.txt", images="{camera}.png")
    assert len(res.cameras) == 16
    _check_rig(empty_scene, cap.rig, res.cameras, res.root)


# -- the render ------------------------------------------------------------------------------
W, H = 160, 120
FX, FY, CX, CY = 150.0, 180.0, 70.3, 66.8
RADIUS, DEPTH = 0.15, 6.0
#: Where the spheres' centres project (OpenCV px): off-centre in every direction.
TARGETS = np.array([[25.0, 22.0], [132.0, 30.0], [40.0, 96.0], [118.4, 88.7], [71.0, 60.0]])


def _ellipse_centre(cam, X, r):
    """Centre (px) of the image of a sphere of radius r at X: the image is the conic
    (p.C)^2 = |p|^2 (|C|^2 - r^2) with p = (x, y, 1) and C the centre in camera coords,
    whose centre is (Cx, Cy) * Cz / (Cz^2 - r^2), not the projection (Cx, Cy) / Cz."""
    C = cam.to_camera(X)[0]
    x, y = C[:2] * C[2] / (C[2] ** 2 - r * r)
    return np.array([cam.fx * x + cam.skew * y + cam.cx, cam.fy * y + cam.cy])


def _render(scene, path):
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = 64
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.max_bounces = 0
    cy.seed = 1
    # A 1-px box filter makes each pixel the area average of what it sees: the weighted
    # centroid is then the centroid of the sphere's image (no filter lobe or blur).
    cy.pixel_filter_type = "BOX"
    cy.filter_width = 1.0
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(path)
    scene.world = None
    scene.render.film_transparent = True  # background exactly 0 (premultiplied RGB)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path))
    px = np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], img.channels)
    bpy.data.images.remove(img)
    return px[::-1, :, 0]  # Blender's rows run bottom-up; OpenCV's top-down


def test_render_puts_spheres_where_core_projects_them(empty_scene, tmp_path):
    import cv2
    from elastic_mesh_capture.core.capture import Camera, Rig

    R = rotation([0.3, -0.5, 0.2])
    t = np.array([0.4, -0.2, 1.5])
    cam = Camera("cam", W, H, [[FX, 0, CX], [0, FY, CY], [0, 0, 1]], [], R, t)
    root, _ = write_capture(tmp_path / "cap", rig=Rig([cam]), still=True, masks=False)
    cap, res = _import(empty_scene, root)
    obj = res.cameras[0]
    assert empty_scene.camera == obj and empty_scene.render.pixel_aspect_x == pytest.approx(1.2)
    obj.data.clip_start, obj.data.clip_end = 0.1, 100.0
    cam = cap.rig[0]  # as read back from the calibration file

    # sphere centres in calibration coordinates, at depth DEPTH along each target's ray
    xn = np.stack([(TARGETS[:, 0] - CX) / FX, (TARGETS[:, 1] - CY) / FY, np.ones(len(TARGETS))], 1)
    X = (DEPTH * xn - t) @ R  # R^T (X_cam - t)
    mat = bpy.data.materials.new("emit")
    if mat.node_tree is None:  # Blender < 5 makes node trees on request
        mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 1.0
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(em.outputs[0], out.inputs["Surface"])
    for i, p in enumerate(X):
        bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=RADIUS)
        s = bpy.context.active_object
        s.data.materials.append(mat)
        s.parent = res.root
        s.matrix_parent_inverse.identity()
        s.location = p  # in the capture root's = calibration coordinates
    img = _render(empty_scene, tmp_path / "render.exr")
    assert img.shape == (H, W)

    n, labels = cv2.connectedComponents((img > 0).astype(np.uint8))
    assert n - 1 == len(X), f"{n - 1} blobs for {len(X)} spheres"
    vv, uu = np.mgrid[0:H, 0:W]
    proj = cam.project(X)
    expect = np.array([_ellipse_centre(cam, p, RADIUS) for p in X])
    bias = np.linalg.norm(expect - proj, axis=1)
    # The perspective bias of a sphere's image (ellipse centre - projected centre) is
    # f |x_n| r^2 / (Z^2 - r^2): with f ~ 150-180 px, |x_n| up to ~0.3, r = 0.15, Z = 6 that
    # is 0.045 px at most here (computed exactly by _ellipse_centre). It is well under the
    # 0.1 px budget, and the centroid is also checked against the ellipse centre itself.
    assert bias.max() < 0.05
    errs = []
    for k in range(1, n):
        w = np.where(labels == k, img, 0.0)
        c = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
        j = int(np.argmin(np.linalg.norm(proj - c, axis=1)))
        assert w.sum() > 40  # a full sphere of ~8 x 10 px, not a sliver
        errs.append((np.linalg.norm(c - proj[j]), np.linalg.norm(c - expect[j])))
    errs = np.array(errs)
    print(f"centroid - projection: max {errs[:, 0].max():.4f} px; centroid - ellipse centre: "
          f"max {errs[:, 1].max():.4f} px; perspective bias max {bias.max():.4f} px")
    assert errs[:, 0].max() < 0.1
    # measured 0.010 px: what is left is sampling noise and the UV sphere's facets
    assert errs[:, 1].max() < 0.03
