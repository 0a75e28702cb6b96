"""A synthetic capture for force and deformation tests: a procedurally textured sphere of radius
``r`` at the origin, ray cast in numpy into cameras placed around it (OpenCV conventions)."""
from __future__ import annotations

import numpy as np

from elastic_mesh_capture.core.capture import Camera
from elastic_mesh_capture.core.forces import Frame, View


def look_at(center, target=(0, 0, 0), up=(0, 0, 1)):
    """World-to-camera (R, t) for a camera at ``center`` looking at ``target`` (OpenCV axes)."""
    c = np.asarray(center, float)
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, (0, 1, 0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c


def ring_cameras(n=8, distance=4.0, width=160, height=120, f=None, elevations=(0.35, -0.35)):
    """``n`` cameras on two rings (alternating elevation, radians) looking at the origin."""
    f = f or 1.2 * width
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        el = elevations[i % len(elevations)]
        c = distance * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        R, t = look_at(c)
        K = [[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]
        cams.append(Camera(f"cam{i}", width, height, K, None, R, t))
    return cams


def texture(X):
    """RGB in [0, 1] as a smooth function of the 3D point (n, 3)."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    r = 0.5 + 0.4 * np.sin(9 * x + 3 * np.sin(5 * y))
    g = 0.5 + 0.4 * np.sin(8 * y - 4 * z)
    b = 0.5 + 0.4 * np.cos(7 * z + 6 * x * y)
    return np.stack([r, g, b], axis=1)


def render_sphere(camera: Camera, radius=1.0, tex=texture):
    """Ray-cast image (H, W, 3) float32 and mask (H, W) bool of the textured sphere."""
    H, W = camera.height, camera.width
    ys, xs = np.mgrid[0:H, 0:W]
    uv = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    d = camera.ray_directions(uv)
    o = camera.center
    b = d @ o
    disc = b * b - (o @ o - radius * radius)
    hit = disc > 0
    s = -b[hit] - np.sqrt(disc[hit])
    X = o + s[:, None] * d[hit]
    img = np.full((H * W, 3), 0.1, np.float32)
    img[hit] = tex(X)
    return img.reshape(H, W, 3), hit.reshape(H, W)


def sphere_frame(n_cams=8, radius=1.0, number=0, **kw) -> Frame:
    views = []
    for cam in ring_cameras(n_cams, **kw):
        img, mask = render_sphere(cam, radius)
        views.append(View(cam, img, mask))
    return Frame(number, views)
