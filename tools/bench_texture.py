"""Time core.texture on a ~20k-vertex mesh: the atlas, and bakes of a 1024^2 texture from
8 cameras at 320x240 and 20 cameras at 1024x768 (median of 3 runs each).

    .venv/bin/python tools/bench_texture.py
"""
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tools.pkg import load_package  # noqa: E402

load_package()
from elastic_mesh_capture.core import texture as T  # noqa: E402
from elastic_mesh_capture.core.capture import Camera  # noqa: E402


def bumpy_torus(n_u=200, n_v=100, R=0.6, r=0.25):
    """Closed genus-1 mesh with n_u * n_v vertices, bumpy so its normals point everywhere."""
    u = np.linspace(0, 2 * np.pi, n_u, endpoint=False)
    v = np.linspace(0, 2 * np.pi, n_v, endpoint=False)
    U, W = np.meshgrid(u, v, indexing="ij")
    rr = r * (1 + 0.25 * np.sin(5 * U) * np.cos(3 * W))
    V = np.stack([(R + rr * np.cos(W)) * np.cos(U), (R + rr * np.cos(W)) * np.sin(U),
                  rr * np.sin(W) * 2.5], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_u), np.arange(n_v), indexing="ij")
    a = i * n_v + j
    b = ((i + 1) % n_u) * n_v + j
    c = ((i + 1) % n_u) * n_v + (j + 1) % n_v
    d = i * n_v + (j + 1) % n_v
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                        np.stack([a, c, d], -1).reshape(-1, 3)]).astype(np.int32)
    return V, F


def ring(n, width, height, distance=3.0):
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        el = 0.4 if k % 2 else -0.2
        C = distance * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        z = -C / np.linalg.norm(C)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        f = 1.1 * width
        cams.append(Camera(f"c{k}", width, height, [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]],
                           [-0.05, 0.01, 0, 0], R, -R @ C))
    return cams


def median_time(fn, n=3):
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main():
    V, F = bumpy_torus()
    print(f"mesh: {len(V)} vertices, {len(F)} faces")
    t = median_time(lambda: T.uv_atlas(V, F, size=1024))
    uv, charts = T.uv_atlas(V, F, size=1024)
    print(f"uv_atlas 1024: {t:.2f} s, {charts.max() + 1} charts, "
          f"UV area used {T.uv_face_areas(uv).sum():.2f}")
    rng = np.random.default_rng(0)
    for n, w, h in ((8, 320, 240), (20, 1024, 768)):
        cams = ring(n, w, h)
        imgs = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in cams]
        t = median_time(lambda: T.bake_texture(V, F, uv, cams, imgs, size=1024))
        _, cov = T.bake_texture(V, F, uv, cams, imgs, size=1024)
        print(f"bake_texture 1024^2, {n} cameras {w}x{h}: {t:.2f} s "
              f"(seen {np.mean(cov[cov > 0] == T.SEEN):.3f} of chart texels)")


if __name__ == "__main__":
    main()
