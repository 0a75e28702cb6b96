"""Presets for the synthetic ground-truth captures: each builds a calibrated rig and a moving,
deforming subject (numpy only, deterministic), handed to ``render_capture.py`` as a :class:`Spec`.

Add a preset with the :func:`preset` decorator: ``@preset("name", sizes=("small", "full"))`` on
a function ``fn(size) -> Spec``. Small sizes are committed under ``samples/<name>/`` (a few MB);
full sizes are rendered on demand into ``~/.cache/elastic_mesh_capture/<name>-full``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import geometry as geo
from elastic_mesh_capture.core.capture import Camera, Rig

__all__ = ["Spec", "PRESETS", "SIZES", "preset", "ring_rig"]


@dataclass
class Spec:
    """Everything a preset hands the renderer.

    Attributes
    ----------
    rig : Rig
    faces : (m, 3) int32
    uv : (m, 3, 2) float
        Per-corner texture coordinates into ``texture`` (v = 0 at the image's bottom row).
    vertices : (T, n, 3) float
        Ground-truth vertices of every frame, world units, z up.
    frames : (T,) int
        Frame numbers.
    texture : (h, w, 3) float32
        RGB in [0, 1], row 0 at the top.
    height : float
        Subject height (world units), for scale-free metrics.
    fps : float
    samples : int
        Cycles samples per pixel.
    part : (n,) int, part_names : list of str
        Per-vertex part labels (e.g. "sleeve", "skin") for benchmarks.
    """

    rig: Rig
    faces: np.ndarray
    uv: np.ndarray
    vertices: np.ndarray
    frames: np.ndarray
    texture: np.ndarray
    height: float
    fps: float = 24.0
    samples: int = 32
    part: np.ndarray | None = None
    part_names: list = field(default_factory=lambda: ["body"])
    notes: str = ""


PRESETS: dict[str, Callable[[str], Spec]] = {}
SIZES: dict[str, tuple[str, ...]] = {}


def preset(name: str, sizes=("small", "full")):
    """Register ``fn(size) -> Spec`` as preset ``name`` (decorator)."""
    def deco(fn):
        PRESETS[name] = fn
        SIZES[name] = tuple(sizes)
        return fn
    return deco


# -- timing -------------------------------------------------------------------------------------
FPS = 25.0
"""Frame rate the captures are sampled at: the paper's 25 fps. A performer moves about 1-2 % of
their height per frame at that rate, so the presets advance their animation cycles by a small
step per frame (below) instead of playing a whole cycle in the few frames a capture holds."""
SAMPLE_DTAU = 1.0 / 36
"""Fraction of the sample's animation cycle per frame (the cycle lasts 36 frames, 1.44 s)."""
KIMONO_DTAU = 1.0 / 30
"""Fraction of the kimono's animation cycle per frame (the cycle lasts 30 frames, 1.2 s)."""
GLIDE = 0.012
"""Kimono: the figure glides (slow walk) this far per frame, world units (0.7 % of its height)."""


# -- rigs ---------------------------------------------------------------------------------------
def ring_rig(n: int, size, heights, distance: float, target, focal: float, seed: int,
             aspect_jitter: float = 0.03, pp_jitter: float = 8.0) -> Rig:
    """``n`` cameras on a ring around ``target``, alternating between ``heights``.

    Azimuths are evenly spaced; cameras at the second height are offset by half a step, so the
    two rings interleave. Intrinsics vary per camera (deterministically from ``seed``): focal
    length +-4 %, every other camera has fy != fx by up to ``aspect_jitter``, and the principal
    point is off-centre by up to ``pp_jitter`` px. No distortion (Blender cannot render it).

    Parameters
    ----------
    n : int
    size : (width, height) pixels
    heights : sequence of float, camera z (world units)
    distance : float, horizontal distance from the target's vertical axis
    target : (3,) point all cameras look at
    focal : float, nominal focal length in pixels
    seed : int

    Returns
    -------
    Rig
        Cameras named ``cam00``, ``cam01``, ...
    """
    rng = np.random.default_rng(seed)
    W, H = size
    target = np.asarray(target, float)
    cams = []
    for i in range(n):  # over cameras
        level = i % len(heights)
        az = 2 * np.pi * i / n + 0.13
        C = np.array([target[0] + distance * np.cos(az), target[1] + distance * np.sin(az),
                      heights[level]])
        R, t = geo.look_at(C, target)
        fx = focal * (1 + 0.04 * rng.uniform(-1, 1))
        fy = fx * (1 + aspect_jitter * rng.uniform(0.3, 1) * rng.choice([-1, 1])) if i % 2 else fx
        cx = (W - 1) / 2 + rng.uniform(-pp_jitter, pp_jitter)
        cy = (H - 1) / 2 + rng.uniform(-pp_jitter, pp_jitter)
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        cams.append(Camera(f"cam{i:02d}", W, H, K, None, R, t))
    return Rig(cams, source="samples/render_capture.py")


# -- presets ------------------------------------------------------------------------------------
@preset("sample", sizes=("small",))
def sample_preset(size: str = "small") -> Spec:
    """A textured capsule 1.5 units tall that sways and bends, with a bulge travelling up it.

    2,690 vertices; 8 cameras at 320x240 in two interleaved rings; 10 frames at 25 fps (the
    first quarter of the animation cycle, see :data:`SAMPLE_DTAU`). The motion is clearly
    non-rigid (bending over a 5-bone spine, a travelling radial bulge) plus a small
    translation, and the whole surface is richly textured.
    """
    n_along, n_around, height, r0 = 56, 48, 1.5, 0.27
    z0 = 0.05

    def profile(s):  # rounded ends: a superellipse of exponent 3
        return r0 * np.clip(1 - np.abs(2 * s - 1) ** 3, 0, 1) ** (1 / 3)

    body = geo.tube([0, 0, z0], [0, 0, z0 + height], profile, n_along, n_around, pole_inset=0.6,
                    up=(1, 0, 0))
    V0 = body.V
    nb = 5
    heads = np.stack([np.zeros(nb), np.zeros(nb), z0 + height * np.arange(nb) / nb], 1)
    tails = np.vstack([heads[1:], [0, 0, z0 + height]])
    W = geo.segment_weights(V0, np.stack([heads, tails], 1), sharpness=4.0)
    T = 10
    frames = np.arange(T)
    Vs = []
    for f in frames:  # over frames
        tau = f * SAMPLE_DTAU
        # travelling bulge: radial scale about the axis
        s0 = 0.2 + 0.6 * tau
        bulge = 1 + 0.35 * np.exp(-((body.s - s0) / 0.09) ** 2)
        Vb = V0.copy()
        Vb[:, :2] *= bulge[:, None]
        # sway: every joint bends a little about a horizontal axis that turns with time
        psi = 0.4 + 1.6 * tau
        axis = np.array([np.cos(psi), np.sin(psi), 0.0])
        ang = 0.16 * np.sin(2 * np.pi * tau * 0.9 + 0.6 * np.arange(nb)) + 0.06
        ang[0] = 0.05 * np.sin(2 * np.pi * tau)
        Rl = np.stack([geo.rotation(axis, a) for a in ang])
        R, t = geo.chain_transforms(heads, Rl)
        V = geo.skin(Vb, W, R, t)
        V += [0.12 * np.sin(np.pi * tau), 0.08 * tau, 0.0]
        Vs.append(V)
    rig = ring_rig(8, (320, 240), heights=(0.55, 1.6), distance=3.2, target=(0.05, 0.05, 0.8),
                   focal=360.0, seed=7)
    tex = geo.noise_texture(512, seed=3)
    return Spec(rig=rig, faces=body.F, uv=body.UV, vertices=np.stack(Vs), frames=frames,
                texture=tex, height=height, fps=FPS, samples=32, part=body.part,
                part_names=["body"], notes=sample_preset.__doc__)


# -- benchmark presets ---------------------------------------------------------------------------
def _smoothstep(a, b, x):
    u = np.clip((np.asarray(x, float) - a) / (b - a), 0, 1)
    return u * u * (3 - 2 * u)


def _rounded(r_of_s, p: float = 6.0):
    """A radius profile closed smoothly at both ends (superellipse of exponent ``p``)."""
    return lambda s: r_of_s(s) * np.clip(1 - np.abs(2 * s - 1) ** p, 0, 1) ** (1 / p)


def _rotate_z(V, angle):
    """Rotate points about the world z axis by a per-point angle (n,) or scalar (radians)."""
    c, s = np.cos(angle), np.sin(angle)
    out = V.copy()
    out[:, 0] = c * V[:, 0] - s * V[:, 1]
    out[:, 1] = s * V[:, 0] + c * V[:, 1]
    return out


KIMONO_PARTS = ["kimono", "sleeve", "skin"]


def kimono_subject(density: float = 1.0, T: int = 10, dtau: float | None = None):
    """A kimono figure 1.72 units tall: wide sleeves and a hem that sway, rigid arms.

    Parts (``part`` labels): 0 kimono body (torso and skirt, richly textured), 1 sleeves (rich
    texture), 2 skin (head, arms and hands: almost uniform). Each arm is one tube skinned to two
    bones (upper arm, forearm) with sharp weights, so arm segments move rigidly; a sleeve is a
    wide, flat tube hanging under its arm, skinned to the same bones plus a pendulum-like sway
    that grows with distance from the arm (non-rigid); the hem swings with a travelling wave
    that grows towards the floor; the upper body twists a little about the vertical, and the
    whole figure glides slowly (:data:`GLIDE` per frame).

    Parameters
    ----------
    density : float
        Mesh resolution multiplier (1 gives ~6,700 vertices; vertex count grows as density^2).
    T : int
        Number of frames.
    dtau : float, optional
        Fraction of the animation cycle per frame (default :data:`KIMONO_DTAU`, the 25 fps
        rate); ``1 / (T - 1)`` plays the whole cycle.

    Returns
    -------
    mesh : geometry.Tube (rest pose), vertices : (T, n, 3), height : float
    """
    dtau = KIMONO_DTAU if dtau is None else float(dtau)
    d = float(density)
    na = lambda k: max(4, int(round(k * d)))  # noqa: E731
    zb, zt = 0.02, 1.47
    zs = np.array([0.02, 0.08, 0.5, 0.92, 1.15, 1.32, 1.47])
    rs = np.array([0.33, 0.33, 0.28, 0.19, 0.21, 0.2, 0.1])
    body = geo.tube([0, 0, zb], [0, 0, zt], _rounded(lambda s: np.interp(zb + (zt - zb) * s, zs, rs), 10),
                    na(60), na(48), uv_rect=(0, 0, 1 / 3, 1), part=0, squash=(0.7, 1.0),
                    pole_inset=0.3, up=(1, 0, 0))
    head = geo.tube([0, 0, 1.42], [0, 0, 1.72], _rounded(lambda s: 0.09 + 0 * s, 2.5), na(18),
                    na(20), uv_rect=(2 / 3, 0, 1 / 3, 1), part=2, pole_inset=0.6, up=(1, 0, 0))
    tubes = [body, head]
    arm_info = []
    for side in (1, -1):  # left (+x), right (-x)
        S = np.array([0.16 * side, 0.0, 1.36])
        dirn = np.array([np.cos(np.radians(20)) * side, 0.0, -np.sin(np.radians(20))])
        L = 0.62
        arm = geo.tube(S, S + L * dirn, _rounded(lambda s: 0.045 - 0.01 * s, 4), na(30), na(16),
                       uv_rect=(2 / 3, 0, 1 / 3, 1), part=2, pole_inset=0.5, up=(0, 1, 0))
        down = np.cross(dirn, [0, side, 0])  # perpendicular to the arm, in the frontal plane
        down = down if down[2] < 0 else -down
        a0 = S + 0.04 * dirn + 0.09 * down
        sleeve = geo.tube(a0, a0 + 0.42 * dirn, _rounded(lambda s: 0.14 + 0 * s, 5), na(36), na(32),
                          uv_rect=(1 / 3, 0, 1 / 3, 1), part=1, squash=(1.0, 0.42),
                          pole_inset=0.4, up=(0, 1, 0))
        tubes += [arm, sleeve]
        arm_info.append((side, S, dirn, L, down))
    mesh = geo.concatenate(tubes)
    V0, part = mesh.V, mesh.part
    nb = len(body.V) + len(head.V)
    sizes = [len(t.V) for t in tubes]
    starts = np.cumsum([0] + sizes)
    frames_V = []
    for f in range(T):  # over frames
        tau = f * dtau
        w2 = 2 * np.pi * tau
        V = V0.copy()
        # hem: travelling wave around the skirt, growing towards the floor
        b = slice(0, len(body.V))
        zb_ = V0[b, 2]
        th = np.arctan2(V0[b, 1], V0[b, 0])
        amp = _smoothstep(0.75, 0.0, zb_) ** 1.5
        V[b, 0] += 0.06 * amp * np.sin(w2 + 2 * th)
        V[b, 1] += 0.05 * amp * np.cos(w2 * 1.3 + th)
        for k, (side, S, dirn, L, down) in enumerate(arm_info):
            ia = slice(starts[2 + 2 * k], starts[3 + 2 * k])
            isl = slice(starts[3 + 2 * k], starts[4 + 2 * k])
            elbow = S + 0.5 * L * dirn
            fwd = np.array([0.0, 1.0, 0.0])
            raise_ = (-0.1 + 0.35 * np.sin(w2 + (0 if side > 0 else np.pi / 2))) * side
            flex = 0.5 * (1 - np.cos(w2 * (1.0 if side > 0 else 1.5)))
            heads = np.stack([S, elbow])
            Rl = np.stack([geo.rotation(fwd, raise_), geo.rotation(fwd, flex * side)])
            R, t = geo.chain_transforms(heads, Rl)
            segs = np.stack([np.stack([S, elbow]), np.stack([elbow, S + L * dirn])])
            Wa = geo.segment_weights(V0[ia], segs, sharpness=40.0)  # nearly rigid segments
            V[ia] = geo.skin(V0[ia], Wa, R, t)
            # sleeve: follows the arm bones smoothly, and swings like cloth
            Xs = V0[isl]
            Ws = geo.segment_weights(Xs, segs, sharpness=3.0)
            hang = np.clip(((Xs - S) @ down) / 0.2, 0, 1.5) ** 2
            along = np.clip(((Xs - S) @ dirn) / 0.45, 0, 1)
            Y = Xs + hang[:, None] * (0.07 * np.sin(w2 * 1.7 - 1.2 * along)[:, None] * fwd
                                      + 0.04 * np.cos(w2 * 1.7) * dirn)
            V[isl] = geo.skin(Y, Ws, R, t)
        # upper body twists about the vertical axis; the hem follows half-way
        twist = 0.18 * np.sin(w2) * (0.4 + 0.6 * _smoothstep(0.4, 1.1, V0[:, 2]))
        V = _rotate_z(V, twist)
        V += GLIDE * f * np.array([np.cos(0.4), -np.sin(0.4), 0.0])
        frames_V.append(V)
    return mesh, np.stack(frames_V), 1.72


@preset("kimono", sizes=("small", "full"))
def kimono_preset(size: str = "small") -> Spec:
    """Kimono figure: wide sleeves and hem sway non-rigidly, arms move rigidly; rich cloth texture,
    almost none on skin. small: 8 cams 320x240, 10 frames; full: 12 cams 640x480, 12 frames (25 fps)."""
    if size == "small":
        mesh, V, h = kimono_subject(1.0, 10)
        rig = ring_rig(8, (320, 240), heights=(0.6, 1.7), distance=3.4, target=(0.02, -0.01, 0.86),
                       focal=330.0, seed=11)
    else:
        mesh, V, h = kimono_subject(1.5, 12)
        rig = ring_rig(12, (640, 480), heights=(0.6, 1.8), distance=3.4, target=(0.02, -0.01, 0.86),
                       focal=660.0, seed=11, pp_jitter=16.0)
    tex = geo.atlas([geo.noise_texture(512, seed=21), geo.noise_texture(512, seed=22, grid=8),
                     geo.flat_texture(512, (0.93, 0.78, 0.66), seed=23)])
    return Spec(rig=rig, faces=mesh.F, uv=mesh.UV, vertices=V, frames=np.arange(len(V)), texture=tex,
                height=h, fps=FPS, samples=32, part=mesh.part,
                part_names=KIMONO_PARTS, notes=kimono_subject.__doc__.split("\n\n")[1])


CROSSING_PARTS = ["pelvis", "left_leg", "right_leg"]


def crossing_subject(density: float = 1.0, T: int = 16):
    """Hips and two legs 1.15 units tall; the left leg swings across the front of the right one
    and touches it, so the silhouettes merge (the apparent topology changes).

    Parts: 0 pelvis (textured, so a tracker has an anchor), 1 left leg, 2 right leg (both almost
    uniformly coloured, i.e. poor texture). Each leg is one rigid tube pivoting about its hip.
    The left foot moves from a wide stance to in front of and beyond the right foot, the right
    foot steps back a little, so the legs cross with their surfaces just touching around knee
    height (they interpenetrate by a few millimetres at most).
    """
    d = float(density)
    na = lambda k: max(4, int(round(k * d)))  # noqa: E731
    pelvis = geo.tube([0, 0, 0.78], [0, 0, 1.15], _rounded(lambda s: 0.22 + 0 * s, 3), na(20), na(40),
                      uv_rect=(0, 0, 1 / 3, 1), part=0, squash=(0.65, 1.0), pole_inset=0.5,
                      up=(1, 0, 0))
    hips = {1: np.array([0.1, 0.0, 0.92]), 2: np.array([-0.1, 0.0, 0.92])}
    L = 0.9
    prof = _rounded(lambda s: 0.085 - 0.035 * s, 5)
    legs = {k: geo.tube(hips[k], hips[k] - [0, 0, L], prof, na(50), na(24),
                        uv_rect=((k) / 3, 0, 1 / 3, 1), part=k, pole_inset=0.4, up=(0, 1, 0))
            for k in (1, 2)}
    mesh = geo.concatenate([pelvis, legs[1], legs[2]])
    n0, n1 = len(pelvis.V), len(legs[1].V)
    sl = {1: slice(n0, n0 + n1), 2: slice(n0 + n1, n0 + 2 * n1)}
    Vs = []
    for f in range(T):  # over frames
        tau = f / max(T - 1, 1)
        # half linear, half eased: the foot's peak speed is 1.25x its mean (smoothstep alone:
        # 1.5x), so at 16 frames no vertex moves more than ~4 % of the height per frame
        s = 0.5 * tau + 0.5 * _smoothstep(0, 1, tau)
        feet = {1: np.array([0.24 - 0.52 * s, -0.15 * s, 0.02]),
                2: np.array([-0.2 + 0.07 * s, 0.1 * s, 0.02])}
        V = mesh.V.copy()
        for k in (1, 2):
            rest = np.array([0, 0, -1.0])
            new = feet[k] - hips[k]
            new /= np.linalg.norm(new)
            ax = np.cross(rest, new)
            ang = np.arctan2(np.linalg.norm(ax), rest @ new)
            R = geo.rotation(ax, ang) if np.linalg.norm(ax) > 1e-9 else np.eye(3)
            V[sl[k]] = (mesh.V[sl[k]] - hips[k]) @ R.T + hips[k]
        # the pelvis tilts with the stance
        V[:n0] = _rotate_z(mesh.V[:n0], 0.15 * s)
        # the whole figure drifts sideways a little (a performer never stands still)
        V += [0.0, 0.1 * tau, 0.0]
        Vs.append(V)
    return mesh, np.stack(Vs), 1.15


@preset("crossing", sizes=("small", "full"))
def crossing_preset(size: str = "small") -> Spec:
    """Two legs cross and touch (apparent topology change); poor texture on the legs.
    small: 8 cams 320x240, 16 frames; full: 12 cams 640x480, 16 frames (25 fps; the legs touch
    at the last frame)."""
    if size == "small":
        mesh, V, h = crossing_subject(1.0, 16)
        rig = ring_rig(8, (320, 240), heights=(0.35, 1.5), distance=2.6, target=(0.0, 0.0, 0.58),
                       focal=330.0, seed=13)
    else:
        mesh, V, h = crossing_subject(1.5, 16)
        rig = ring_rig(12, (640, 480), heights=(0.35, 1.5), distance=2.6, target=(0.0, 0.0, 0.58),
                       focal=660.0, seed=13, pp_jitter=16.0)
    tex = geo.atlas([geo.noise_texture(512, seed=31),
                     geo.flat_texture(512, (0.35, 0.45, 0.75), seed=32),
                     geo.flat_texture(512, (0.75, 0.42, 0.3), seed=33)])
    return Spec(rig=rig, faces=mesh.F, uv=mesh.UV, vertices=V, frames=np.arange(len(V)), texture=tex,
                height=h, fps=FPS, samples=32, part=mesh.part,
                part_names=CROSSING_PARTS, notes=crossing_subject.__doc__.split("\n\n")[0])


@preset("scale", sizes=("full",))
def scale_preset(size: str = "full") -> Spec:
    """Speed benchmark: the kimono figure meshed at ~35,000 vertices, 15 cameras at 1024x768,
    6 frames (full only; rendered on demand, about an hour on 2 cores)."""
    mesh, V, h = kimono_subject(2.32, 6)
    rig = ring_rig(15, (1024, 768), heights=(0.6, 1.8), distance=3.4, target=(0.02, -0.01, 0.86),
                   focal=1050.0, seed=17, pp_jitter=24.0)
    tex = geo.atlas([geo.noise_texture(1024, seed=21, scales=(48.0, 12.0), grid=32),
                     geo.noise_texture(1024, seed=22, scales=(48.0, 12.0), grid=16),
                     geo.flat_texture(1024, (0.93, 0.78, 0.66), seed=23)])
    return Spec(rig=rig, faces=mesh.F, uv=mesh.UV, vertices=V, frames=np.arange(len(V)), texture=tex,
                height=h, fps=FPS, samples=24, part=mesh.part, part_names=KIMONO_PARTS,
                notes="kimono subject at scale: " + kimono_subject.__doc__.split("\n\n")[1])
