"""Render synthetic ground-truth multi-view captures with the bpy module's Cycles (CPU, headless).

Usage (from the repository root)::

    .venv/bin/python samples/render_capture.py sample --out samples/sample
    .venv/bin/python samples/render_capture.py PRESET [--size small|full] [--out DIR]
    .venv/bin/python samples/render_capture.py --list

A *preset* (``presets.py``) is a function ``preset(size) -> Spec`` registered with ``@preset``; it builds the
calibrated rig (core :class:`Camera` objects, OpenCV conventions, world z up) and the subject
(numpy, deterministic: fixed faces and per-corner UVs, one vertex array per frame). The
renderer then creates the Blender cameras with ``addon.cameras.camera_to_blender`` (so the
Blender cameras *are* the calibration), writes the subject's vertices into one Blender mesh per
frame, and renders every camera of every frame.

Output folder::

    capture.json                      core.capture_file format
    calibration.yaml                  core.calibration.opencv.write_opencv
    images/{camera}/{frame:04d}.png   8-bit RGB, subject over black
    masks/{camera}/{frame:04d}.png    8-bit, 255 where the render's alpha > 0.5, else 0
    ground_truth.npz                  faces (m,3) int32, vertices (T,n,3) float32, frames (T,)
                                      int32, uv (m,3,2) float32 per corner, part (n,) int32,
                                      part_names, height (float)
    render.json                       preset, size, settings, timings (not read by the loader)
    render.partial.json               while rendering only: the digest of the spec

An interrupted render (Ctrl-C, a killed job) resumes: when ``render.partial.json`` holds the
same digest (preset, size, samples, geometry, texture, cameras), views whose image and mask
are both on disk are kept and only the rest are rendered (``render.json`` counts them as
``resumed_views``). Each PNG is written under a temporary name and renamed, the mask last.
While one process renders a capture (``render.partial.json`` names its pid), another that asks
for the same capture (a second benchmark on a shared cache) waits for it instead of rendering
the same views again.

Choices: Cycles with a fixed seed and OIDN denoising so reruns are reproducible and PNGs
compress; the "Standard" view transform so texture colours reach the images unchanged;
``film_transparent`` so masks come from alpha; a sun plus a grey world for ambient light; the
pixel filter is Cycles' default (1.5 px Blackman-Harris), symmetric, so the alpha = 0.5 contour
is the geometric silhouette to well under a pixel.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))
from tools.pkg import load_package  # noqa: E402

load_package()
from presets import PRESETS, SIZES, Spec  # noqa: E402

CACHE = Path.home() / ".cache" / "elastic_mesh_capture"
FORMAT_VERSION = 1


# -- Blender side -------------------------------------------------------------------------------
def _setup_scene(spec: Spec, texture_path: Path):
    import bpy

    from elastic_mesh_capture.addon.cameras import camera_to_blender

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = int(spec.samples)
    cy.use_adaptive_sampling = False  # deterministic, uniform noise
    cy.seed = 0
    cy.max_bounces = 3
    cy.diffuse_bounces = 2
    cy.glossy_bounces = 1
    cy.transmission_bounces = 0
    cy.transparent_max_bounces = 2
    cy.use_denoising = True
    try:
        cy.denoiser = "OPENIMAGEDENOISE"
    except TypeError:  # built without OIDN
        cy.use_denoising = False
    scene.render.film_transparent = True
    scene.render.use_persistent_data = True
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.image_settings.color_depth = "8"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.render.use_motion_blur = False

    world = bpy.data.worlds.new("ambient")
    if bpy.app.version < (5, 0, 0):        # node trees always on from 5.0 (use_nodes deprecated)
        world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.45, 0.45, 0.45, 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world

    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = 2.5
    sun_data.angle = np.radians(10)
    sun = bpy.data.objects.new("sun", sun_data)
    scene.collection.objects.link(sun)
    from mathutils import Euler

    sun.rotation_euler = Euler((np.radians(40), 0.0, np.radians(30)))

    # subject mesh with fixed topology and per-corner UVs
    V0 = spec.vertices[0].astype(np.float32)
    mesh = bpy.data.meshes.new("subject")
    mesh.from_pydata(V0.tolist(), [], spec.faces.tolist())
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", spec.uv.astype(np.float32).ravel())
    mesh.polygons.foreach_set("use_smooth", np.ones(len(spec.faces), bool))
    mesh.update()
    if len(mesh.vertices) != len(V0) or len(mesh.polygons) != len(spec.faces):
        raise RuntimeError("Blender changed the subject's topology on import "
                           f"({len(mesh.vertices)} vertices, {len(mesh.polygons)} faces)")
    obj = bpy.data.objects.new("subject", mesh)
    scene.collection.objects.link(obj)

    img = bpy.data.images.load(str(texture_path))
    img.pack()
    mat = bpy.data.materials.new("subject")
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    bsdf.inputs["Roughness"].default_value = 0.7
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = img
    tex.interpolation = "Linear"
    uvn = nt.nodes.new("ShaderNodeUVMap")
    uvn.uv_map = "UVMap"
    nt.links.new(uvn.outputs["UV"], tex.inputs["Vector"])
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    mesh.materials.append(mat)

    coll = bpy.data.collections.new("cameras")
    scene.collection.children.link(coll)
    cam_objs = [camera_to_blender(c, coll) for c in spec.rig]
    return scene, mesh, cam_objs


def _save_render(tmp_png: Path, image_path: Path, mask_path: Path):
    import cv2

    bgra = cv2.imread(str(tmp_png), cv2.IMREAD_UNCHANGED)
    if bgra is None or bgra.ndim != 3 or bgra.shape[2] != 4:
        raise RuntimeError(f"{tmp_png}: expected an RGBA render")
    a = bgra[..., 3:4].astype(np.float32) / 255.0
    # PNG holds straight alpha: composite over black so edges are antialiased like a photo
    rgb = np.round(bgra[..., :3].astype(np.float32) * a).astype(np.uint8)
    mask = np.where(bgra[..., 3] > 127, 255, 0).astype(np.uint8)
    # written under temporary names and renamed, the mask last: a view whose mask exists is
    # complete (what resuming an interrupted render relies on)
    for path, img in ((image_path, rgb), (mask_path, mask)):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".part.png")
        if not cv2.imwrite(str(tmp), img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
            raise RuntimeError(f"{tmp}: could not write the render")
        os.replace(tmp, path)


def _signature(spec: "Spec", name: str, size: str) -> str:
    """Digest of everything that decides the pixels of a capture (to resume a render only
    into views rendered with the same settings)."""
    import hashlib

    h = hashlib.sha256(f"{FORMAT_VERSION}|{name}|{size}|{int(spec.samples)}".encode())
    for a in (spec.vertices, spec.faces, spec.uv, spec.texture, np.asarray(spec.frames)):
        h.update(np.ascontiguousarray(a).tobytes())
    for c in spec.rig:
        h.update(f"{c.name}|{c.width}x{c.height}".encode())
        for a in (c.K, c.R, c.t, c.dist):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
    return h.hexdigest()


def render_spec(spec: Spec, out, name: str = "capture", size: str = "small", log=print) -> dict:
    """Render ``spec`` into the capture folder ``out`` (layout: module docstring).

    Returns
    -------
    dict
        What was written to ``render.json``: settings and timings in seconds.
    """
    import bpy
    import cv2

    from elastic_mesh_capture.addon.cameras import apply_camera_render_settings
    from elastic_mesh_capture.core.calibration.opencv import write_opencv

    out = Path(out)
    T, n = spec.vertices.shape[:2]
    if spec.faces.max() >= n or spec.uv.shape != (len(spec.faces), 3, 2):
        raise ValueError(f"preset {name!r}: faces/uv do not match {n} vertices")
    # An interrupted render of the same spec resumes: its finished views are kept.
    sig = _signature(spec, name, size)
    partial = out / "render.partial.json"
    resume = partial.exists() and json.loads(partial.read_text()).get("signature") == sig
    if not resume:
        for sub in ("images", "masks"):
            if (out / sub).exists():
                shutil.rmtree(out / sub)
    (out / "render.json").unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    partial.write_text(json.dumps({"signature": sig, "preset": name, "size": size,
                                   "pid": os.getpid(), "host": _host()}) + "\n")
    skipped = 0
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="emc_render_") as td:
        td = Path(td)
        tex_path = td / "texture.png"
        tex8 = np.round(np.clip(spec.texture, 0, 1) * 255).astype(np.uint8)
        cv2.imwrite(str(tex_path), cv2.cvtColor(tex8, cv2.COLOR_RGB2BGR))
        scene, mesh, cam_objs = _setup_scene(spec, tex_path)
        t_setup = time.perf_counter() - t_start
        tmp_png = td / "render.png"
        scene.render.filepath = str(tmp_png)
        per_frame = []
        for fi, frame in enumerate(spec.frames):  # over frames and cameras
            t0 = time.perf_counter()
            mesh.vertices.foreach_set("co", spec.vertices[fi].astype(np.float32).ravel())
            mesh.update()
            for cam, obj in zip(spec.rig, cam_objs):
                image_path = out / "images" / cam.name / f"{int(frame):04d}.png"
                mask_path = out / "masks" / cam.name / f"{int(frame):04d}.png"
                if resume and image_path.exists() and mask_path.exists():
                    skipped += 1
                    continue
                apply_camera_render_settings(scene, obj)
                bpy.ops.render.render(write_still=True)
                _save_render(tmp_png, image_path, mask_path)
            per_frame.append(time.perf_counter() - t0)
            log(f"  frame {int(frame)}: {len(spec.rig)} cameras in {per_frame[-1]:.1f} s")
    write_opencv(spec.rig, out / "calibration.yaml")
    V32 = spec.vertices.astype(np.float32)  # exactly what Blender rendered (float32 coords)
    np.savez_compressed(out / "ground_truth.npz", faces=spec.faces.astype(np.int32),
                        vertices=V32, frames=np.asarray(spec.frames, np.int32),
                        uv=spec.uv.astype(np.float32),
                        part=(spec.part if spec.part is not None else np.zeros(n)).astype(np.int32),
                        part_names=np.array(spec.part_names), height=np.float64(spec.height))
    capture = {
        "name": name,
        "calibration": "calibration.yaml",
        "images": "images/{camera}/{frame:04d}.png",
        "masks": "masks/{camera}/{frame:04d}.png",
        "frames": [int(spec.frames[0]), int(spec.frames[-1])],
        "fps": float(spec.fps),
        "ground_truth": "ground_truth.npz",
    }
    (out / "capture.json").write_text(json.dumps(capture, indent=2) + "\n")
    info = {
        "format_version": FORMAT_VERSION, "preset": name, "size": size,
        "cameras": len(spec.rig), "resolution": [spec.rig[0].width, spec.rig[0].height],
        "frames": len(spec.frames), "vertices": int(n), "faces": int(len(spec.faces)),
        "samples": int(spec.samples), "denoiser": scene.cycles.denoiser if scene.cycles.use_denoising else None,
        "blender": bpy.app.version_string, "threads": scene.render.threads,
        "setup_seconds": round(t_setup, 2), "render_seconds": round(sum(per_frame), 2),
        "seconds_per_image": round(sum(per_frame) / max(1, len(spec.frames) * len(spec.rig) - skipped), 3),
        "notes": " ".join((spec.notes or "").split()),
        "resumed_views": skipped,
    }
    (out / "render.json").write_text(json.dumps(info, indent=2) + "\n")
    partial.unlink(missing_ok=True)
    return info


def _host() -> str:
    import socket

    return socket.gethostname()


def render_in_progress(out: Path, quiet_seconds: float = 600.0) -> bool:
    """Is another process rendering into ``out`` right now? True when ``render.partial.json``
    exists and names a live process on this host, or (written without one) when a file in the
    folder changed within ``quiet_seconds``."""
    partial = Path(out) / "render.partial.json"
    if not partial.exists():
        return False
    try:
        info = json.loads(partial.read_text())
    except (OSError, ValueError):
        info = {}
    pid = info.get("pid")
    if pid and info.get("host") == _host():
        if int(pid) == os.getpid():
            return False
        try:
            os.kill(int(pid), 0)
            return True
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
    newest = max((p.stat().st_mtime for p in Path(out).rglob("*.png")), default=partial.stat().st_mtime)
    return time.time() - newest < quiet_seconds


def default_out(name: str, size: str) -> Path:
    """Where a preset's capture goes by default: committed small ones under samples/, full ones
    in the cache outside git (``~/.cache/elastic_mesh_capture/<preset>-full``)."""
    if size == "small":
        return HERE / name
    return CACHE / f"{name}-{size}"


def ensure_capture(name: str, size: str = "small", out=None, force: bool = False, log=print,
                   samples: int | None = None, frames: int | None = None) -> Path:
    """The capture folder of preset ``name``, rendering it first if it is missing.

    A folder counts as present when its ``render.json`` names the same preset, size and format
    version. This is what benchmarks call to get full-size captures on demand. ``samples``
    (Cycles samples per pixel) and ``frames`` (keep the first N) override the preset's, to
    render a cheaper capture on a busy machine; ``render.json`` records what was used.
    """
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r} (known: {', '.join(sorted(PRESETS))})")
    if size not in SIZES[name]:
        raise ValueError(f"preset {name!r} has sizes {', '.join(SIZES[name])}, not {size!r}")
    out = Path(out) if out is not None else default_out(name, size)
    info_file = out / "render.json"
    if not force and info_file.exists():
        info = json.loads(info_file.read_text())
        if (info.get("preset"), info.get("size"), info.get("format_version")) == (name, size, FORMAT_VERSION):
            return out
    if not force and render_in_progress(out):
        # another job (a second benchmark on a shared cache, a render started by hand) is
        # rendering this capture: wait for it rather than render the same views twice
        log(f"{out}: another process is rendering it; waiting for render.json ...")
        while render_in_progress(out) and not (out / "render.json").exists():
            time.sleep(20)
        if (out / "render.json").exists():
            info = json.loads((out / "render.json").read_text())
            if (info.get("preset"), info.get("size"), info.get("format_version")) == (name, size, FORMAT_VERSION):
                return out
    log(f"rendering preset {name!r} ({size}) into {out}")
    spec = PRESETS[name](size)
    if samples:
        spec.samples = int(samples)
    if frames:
        spec.vertices, spec.frames = spec.vertices[:int(frames)], spec.frames[:int(frames)]
    info = render_spec(spec, out, name=name, size=size, log=log)
    log(f"done: {info['cameras']} cameras x {info['frames']} frames in "
        f"{info['render_seconds']:.1f} s ({info['seconds_per_image']:.2f} s per image)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("preset", nargs="?", help="preset name (see --list)")
    ap.add_argument("--out", help="capture folder (default: samples/<preset> for small, "
                    f"{CACHE}/<preset>-full for full)")
    ap.add_argument("--size", default=None, choices=("small", "full"),
                    help="small (committed, a few MB) or full (cached outside git)")
    ap.add_argument("--force", action="store_true", help="render even if the folder is up to date")
    ap.add_argument("--list", action="store_true", help="list presets and exit")
    ap.add_argument("--samples", type=int, help="Cycles samples per pixel (default: the preset's)")
    ap.add_argument("--frames", type=int, help="render only the first N frames")
    args = ap.parse_args(argv)
    if args.list or not args.preset:
        for k in sorted(PRESETS):
            doc = (PRESETS[k].__doc__ or "").strip().split("\n")[0]
            print(f"{k:10s} sizes: {'/'.join(SIZES[k]):11s} {doc}")
        return 0
    if args.preset not in PRESETS:
        ap.error(f"unknown preset {args.preset!r} (known: {', '.join(sorted(PRESETS))})")
    size = args.size or SIZES[args.preset][0]
    force = args.force or args.out is not None
    ensure_capture(args.preset, size, out=args.out, force=force, samples=args.samples,
                   frames=args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
