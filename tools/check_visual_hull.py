"""Acceptance check for the visual hull (issue 3, item 2) on the real data in ../shared/data.

dome-lkB (20 cameras, 1024x768):
  (a) leave-one-out: the mesh from the other 19 cameras, projected into the left-out one;
      IoU with its mask must be >= 0.93 for every camera;
  (b) all 20: IoU >= 0.96 in every camera.
  Both for the raw iso-surface and for the remeshed mesh (--vertices, default 20000).
middlebury/dinoSparseRing: thresholded silhouettes of the good views (0.19, dilate 10 px,
  erode 7 px, as its README says); the mesh must be closed and inside the README's box, up to
  the dilation's margin. Carved once in the automatic volume and once in the README's box (the
  Middlebury protocol gives the box to reconstruction methods); both are reported.

Usage: .venv/bin/python tools/check_visual_hull.py [--resolution 100] [--vertices 20000]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tools.pkg import load_package  # noqa: E402

load_package()
from elastic_mesh_capture.core import mesh as M  # noqa: E402
from elastic_mesh_capture.core.frames import FrameSource  # noqa: E402
from elastic_mesh_capture.core.remesh import edge_length_cv, isotropic_remesh  # noqa: E402
from elastic_mesh_capture.core.visual_hull import hull_mesh, visual_hull  # noqa: E402

DATA = Path(os.environ.get("EMC_SHARED_DATA", ROOT.parent / "shared" / "data"))
DINO_BOX = (np.array([-0.061897, -0.018874, -0.057845]), np.array([0.010897, 0.068227, 0.015495]))


def silhouette(V, F, cam):
    try:
        from elastic_mesh_capture.core.visibility import mesh_silhouette
        return mesh_silhouette(V, F, cam)
    except ImportError:  # before core.visibility exists: fill the projected triangles
        import cv2
        uv = cam.project(V)
        img = np.zeros((cam.height, cam.width), np.uint8)
        pts = np.round(uv[F] * 16).astype(np.int32)
        cv2.fillPoly(img, list(pts), 1, shift=4)
        return img > 0


def iou(a, b):
    return float((a & b).sum() / (a | b).sum())


def load_dome():
    from elastic_mesh_capture.core.calibration.dome import read_dome
    root = DATA / "dome-lkB"
    rig = read_dome(root / "CalibParamsB.txt")
    src = FrameSource("masks/lkB_{camera:04d}_segmented.png", root=root, kind="masks")
    masks = []
    for c in rig:
        m = src.read(c.name)
        # colour channels only: some of these PNGs carry an opaque alpha channel
        masks.append((m[..., :3].max(axis=2) if m.ndim == 3 else m) > 127)
    return rig, masks


def build(masks, rig, resolution, vertices, bounds=None):
    t0 = time.perf_counter()
    V, F = hull_mesh(visual_hull(masks, rig, resolution=resolution, bounds=bounds))
    t1 = time.perf_counter()
    V2, F2, st = isotropic_remesh(V, F, target_vertices=vertices, return_stats=True)
    t2 = time.perf_counter()
    for f in (F, F2):
        assert M.is_watertight(f) and M.is_manifold(f)
    return (V, F), (V2, F2), st, t1 - t0, t2 - t1


def check_dome(resolution, vertices):
    rig, masks = load_dome()
    print(f"dome-lkB: {len(rig)} cameras, resolution {resolution} (voxel = 1/{resolution} of the "
          f"hull's longest side), remesh target {vertices} vertices")
    (Va, Fa), (Vb, Fb), st, th, tr = build(masks, rig, resolution, vertices)
    all_raw = [iou(silhouette(Va, Fa, c), m) for c, m in zip(rig, masks)]
    all_rm = [iou(silhouette(Vb, Fb, c), m) for c, m in zip(rig, masks)]
    print(f"  all 20: raw {len(Va)} vertices (edge CV {st['cv_before']:.3f}), remeshed {len(Vb)} "
          f"vertices (edge CV {st['cv_after']:.3f}); hull {th:.2f} s, remesh {tr:.2f} s; "
          f"self-intersecting face pairs after remesh: {M.self_intersections(Vb, Fb)}")
    loo_raw, loo_rm = [], []
    for i, cam in enumerate(rig):
        keep = [j for j in range(len(rig)) if j != i]
        sub = rig.subset([rig[j].name for j in keep])
        (V, F), (V2, F2), _, _, _ = build([masks[j] for j in keep], sub, resolution, vertices)
        loo_raw.append(iou(silhouette(V, F, cam), masks[i]))
        loo_rm.append(iou(silhouette(V2, F2, cam), masks[i]))
    print()
    print("  camera | leave-one-out IoU    | all-20 IoU")
    print("         |   raw     remeshed   |   raw     remeshed")
    for i, cam in enumerate(rig):
        print(f"  {cam.name:>6} |  {loo_raw[i]:.4f}   {loo_rm[i]:.4f}    |  {all_raw[i]:.4f}   {all_rm[i]:.4f}")
    print(f"     min |  {min(loo_raw):.4f}   {min(loo_rm):.4f}    |  {min(all_raw):.4f}   {min(all_rm):.4f}")
    ok = min(loo_raw) >= 0.93 and min(loo_rm) >= 0.93 and min(all_raw) >= 0.96 and min(all_rm) >= 0.96
    print(f"  required: leave-one-out >= 0.93, all-20 >= 0.96 -> {'PASS' if ok else 'FAIL'}")
    return ok


def check_dino(resolution, vertices):
    import cv2
    from elastic_mesh_capture.core.calibration.middlebury import read_middlebury
    root = DATA / "middlebury" / "dinoSparseRing"
    rig = read_middlebury(root / "dinoSR_par.txt")
    good = [Path(x).stem for x in (root / "dinoSR_good_silhouette_images.txt").read_text().split()]
    rig = rig.subset(good)
    disk = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))  # noqa: E731
    masks = []
    for c in rig:
        img = cv2.imread(str(root / f"{c.name}.png")).astype(np.float64) / 255.0
        m = (img.max(axis=2) > 0.19).astype(np.uint8)
        m = cv2.erode(cv2.dilate(m, disk(10)), disk(7))
        masks.append(m > 0)
    # The dilation's margin (10 px; net of the erosion 3 px) in world units at the object.
    depth = np.median([c.depth(np.array([(DINO_BOX[0] + DINO_BOX[1]) / 2])) for c in rig])
    f = np.median([c.fx for c in rig])
    margin, net = 10.0 * depth / f, 3.0 * depth / f
    sides = [f"{ax}{sgn}" for ax in "xyz" for sgn in "-+"]
    print(f"dinoSparseRing: {len(rig)} good views; the README's box {DINO_BOX[0]} - {DINO_BOX[1]}, "
          f"height {(DINO_BOX[1] - DINO_BOX[0]).max():.5f}")
    results = {}
    # 1. carved in the volume found from the silhouette cones (the default); 2. carved in the
    # README's box, as the Middlebury protocol supplies it to reconstruction methods.
    for name, bounds in (("automatic volume", None), ("README box as the carving volume", DINO_BOX)):
        (V, F), (V2, F2), st, th, tr = build(masks, rig, resolution, vertices, bounds=bounds)
        lo, hi = V2.min(0), V2.max(0)
        per_side = np.ravel(np.stack([DINO_BOX[0] - lo, hi - DINO_BOX[1]], 1))
        inside = bool(np.all(per_side <= margin))
        closed = bool(M.is_watertight(F2) and M.is_manifold(F2))
        results[name] = inside and closed
        print(f"  {name}: raw {len(V)} vertices, remeshed {len(V2)}; hull {th:.2f} s, remesh "
              f"{tr:.2f} s; closed (watertight and manifold): {closed}")
        print(f"    mesh box {np.round(lo, 5)} - {np.round(hi, 5)}")
        print("    beyond the README box per side (world units; negative = inside): "
              + ", ".join(f"{s} {e:+.5f}" for s, e in zip(sides, per_side)))
        print(f"    inside up to the dilation's 10 px = {margin:.5f} (net of the erosion, 3 px = "
              f"{net:.5f}): {'yes' if inside else 'no'}")
    ys = np.array([c.center[1] for c in rig])
    print(f"  every good view looks from above (camera heights {ys.min():+.3f} to {ys.max():+.3f} "
          f"against the box's top {DINO_BOX[1][1]:+.3f}), so the space under the feet that the "
          "body hides in every view survives the carve unless the volume ends at the box.")
    ok = results["README box as the carving volume"]
    print(f"  required: closed, inside the README's box -> {'PASS' if ok else 'FAIL'}")
    return ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=100)
    ap.add_argument("--vertices", type=int, default=20000)
    ap.add_argument("--skip-dome", action="store_true")
    args = ap.parse_args(argv)
    ok = True
    if not args.skip_dome:
        ok &= check_dome(args.resolution, args.vertices)
        print()
    ok &= check_dino(args.resolution, min(args.vertices, 10000))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
