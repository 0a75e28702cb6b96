"""Cameras, rigs and projection.

Conventions, stated once here where calibrated data enters the project:

* World units are the calibration's own (whatever the calibration file uses).
* Camera axes are OpenCV's: +x right, +y down, +z forward (the viewing direction).
* ``R, t`` map world to camera: ``X_cam = R @ X_world + t``.
* Pixel coordinates are OpenCV's: the *centre* of the top-left pixel is (0, 0), so the
  image spans [-0.5, width - 0.5] x [-0.5, height - 0.5]. Readers of formats with another
  convention (COLMAP, nerfstudio, instant-ngp put the top-left pixel's centre at (0.5, 0.5))
  convert on reading; see :mod:`core.calibration`.
* Distortion coefficients follow OpenCV's order ``(k1, k2, p1, p2[, k3[, k4, k5, k6
  [, s1, s2, s3, s4]]])``. Fewer coefficients mean the rest are zero.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import numpy as np

__all__ = ["Camera", "Rig", "project_points", "undistort_points", "undistort_image"]

_DIST_LENGTHS = (0, 4, 5, 8, 12)


def _as_dist(dist) -> np.ndarray:
    d = np.zeros(12, dtype=np.float64)
    a = np.asarray(dist if dist is not None else [], dtype=np.float64).ravel()
    if a.size > 12:
        if np.any(a[12:] != 0):
            raise ValueError(
                f"{a.size} distortion coefficients given; only OpenCV's first 12 "
                "(k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4) are supported and the tilt terms must be 0")
        a = a[:12]
    d[: a.size] = a
    return d


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated pinhole camera with OpenCV distortion.

    Parameters
    ----------
    name : str
        The camera's name; ``{camera}`` in a frame pattern expands to it.
    width, height : int
        Image size in pixels.
    K : (3, 3) array_like
        Intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in OpenCV pixel
        coordinates (top-left pixel centre at (0, 0)).
    dist : array_like, optional
        OpenCV distortion coefficients (0, 4, 5, 8 or 12 values).
    R : (3, 3) array_like
        World-to-camera rotation.
    t : (3,) array_like
        World-to-camera translation.

    Examples
    --------
    >>> cam = Camera("c0", 640, 480, np.diag([500.0, 500.0, 1.0]) + [[0, 0, 319.5], [0, 0, 239.5], [0, 0, 0]])
    >>> cam.project([[0.0, 0.0, 2.0]])
    array([[319.5, 239.5]])
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(12))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        K = np.array(self.K, dtype=np.float64).reshape(3, 3)
        R = np.array(self.R, dtype=np.float64).reshape(3, 3)
        t = np.array(self.t, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(K)) or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
            raise ValueError(f"camera {self.name!r}: K, R and t must be finite")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise ValueError(f"camera {self.name!r}: K must be upper triangular with fx, fy > 0 "
                             f"and K[2,2] = 1, got {K.tolist()}")
        if abs(np.linalg.det(R) - 1.0) > 1e-4 or np.abs(R @ R.T - np.eye(3)).max() > 1e-4:
            raise ValueError(f"camera {self.name!r}: R is not a rotation (det {np.linalg.det(R):.6f})")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera {self.name!r}: image size {self.width}x{self.height} is not positive")
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "dist", _as_dist(self.dist))
        for a in (self.K, self.R, self.t, self.dist):
            a.setflags(write=False)
        # derived once (the arrays are read-only): the tracker asks for them thousands of
        # times per frame
        center = -self.R.T @ self.t
        center.setflags(write=False)
        object.__setattr__(self, "_center", center)
        object.__setattr__(self, "_has_distortion", bool(np.any(self.dist != 0)))

    # -- derived quantities -------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def skew(self) -> float:
        return float(self.K[0, 1])

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R^T t`` (read-only)."""
        return self._center

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix ``K [R | t]`` (distortion not included)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def has_distortion(self) -> bool:
        return self._has_distortion

    def dist_coeffs(self, n: int | None = None) -> np.ndarray:
        """The shortest OpenCV-length coefficient vector (4, 5, 8 or 12) that holds all non-zero terms."""
        if n is None:
            nz = np.nonzero(self.dist)[0]
            last = int(nz[-1]) + 1 if nz.size else 0
            n = next(k for k in _DIST_LENGTHS if k >= last) or 4
        return self.dist[:n].copy()

    def to_camera(self, X) -> np.ndarray:
        """World points (n, 3) to camera coordinates (n, 3)."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R.T + self.t

    def depth(self, X) -> np.ndarray:
        """Depth (camera z) of world points, (n,)."""
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R[2] + self.t[2]

    def project(self, X) -> np.ndarray:
        """Project world points to pixels with distortion, exactly as ``cv2.projectPoints``.

        Parameters
        ----------
        X : (n, 3) array_like
            World points.

        Returns
        -------
        (n, 2) ndarray
            Pixel coordinates (OpenCV convention). Points behind the camera get NaN.
        """
        return project_points(X, self)

    def ray_directions(self, uv) -> np.ndarray:
        """Unit world-space viewing directions through pixels ``uv`` (n, 2), distortion removed."""
        xn = undistort_points(uv, self)
        d = np.hstack([xn, np.ones((xn.shape[0], 1))]) @ self.R
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def with_(self, **changes) -> "Camera":
        """A copy with some fields replaced."""
        kw = dict(name=self.name, width=self.width, height=self.height, K=self.K,
                  dist=self.dist, R=self.R, t=self.t)
        kw.update(changes)
        return Camera(**kw)

    def __repr__(self) -> str:
        return (f"Camera({self.name!r}, {self.width}x{self.height}, fx={self.fx:.3f}, "
                f"fy={self.fy:.3f}, cx={self.cx:.3f}, cy={self.cy:.3f})")


def _distort_normalized(x: np.ndarray, y: np.ndarray, d: np.ndarray):
    # OpenCV's rational + tangential + thin-prism model. Terms whose coefficients are zero are
    # skipped (most calibrations have k1, k2, p1, p2 and perhaps k3 only): for finite x, y the
    # result is bit for bit that of the whole formula (tests/test_capture.py), in about three
    # quarters of its time with k1, k2, p1, p2, k3 (72 against 99 ms on 2,000,000 points).
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = (float(c) for c in d)
    r2 = x * x
    r2 += y * y
    r4 = r2 * r2 if (k2 or k5 or s2 or s4 or k3 or k6) else None
    r6 = r4 * r2 if (k3 or k6) else None

    def poly(a, b, c):               # 1 + a r2 + b r4 + c r6, in the formula's order
        out = np.full_like(r2, 1.0) if not a else a * r2 + 1.0
        if b:
            out += b * r4
        if c:
            out += c * r6
        return out

    radial = poly(k1, k2, k3)
    if k4 or k5 or k6:
        radial /= poly(k4, k5, k6)
    xd = x * radial
    yd = y * radial
    if p1:
        xd += (2 * p1) * x * y
        yd += p1 * (r2 + 2 * y * y)
    if p2:
        xd += p2 * (r2 + 2 * x * x)
        yd += (2 * p2) * x * y
    for out, a, b in ((xd, s1, s2), (yd, s3, s4)):
        if a:
            out += a * r2
        if b:
            out += b * r4
    return xd, yd


def project_points(X, camera: Camera) -> np.ndarray:
    """Project world points (n, 3) through ``camera`` to OpenCV pixel coordinates (n, 2).

    Matches ``cv2.projectPoints(X, rvec, t, K, dist)``. Points with depth <= 0 map to NaN.
    """
    Xc = camera.to_camera(X)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = Xc[:, 0] / z
        y = Xc[:, 1] / z
    if camera.has_distortion:
        x, y = _distort_normalized(x, y, camera.dist)
    K = camera.K
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[~(z > 0)] = np.nan
    return uv


def undistort_points(uv, camera: Camera, iterations: int = 20, initial=None,
                     tol: float = 1e-12) -> np.ndarray:
    """Pixels (n, 2) to undistorted normalised image coordinates (n, 2).

    The same fixed-point iteration as ``cv2.undistortPoints`` (which uses 5 iterations by
    default; up to ``iterations`` are used here so the result is the exact inverse of
    :func:`project_points` for moderate distortion). It stops early once no coordinate
    changes by more than ``tol``; ``initial`` (n, 2), a guess of the undistorted coordinates
    (the exact ones of nearby pixels, say), makes that take a few iterations instead of ~15.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = camera.K
    y0 = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x0 = (uv[:, 0] - K[0, 2] - K[0, 1] * y0) / K[0, 0]
    if not camera.has_distortion:
        return np.stack([x0, y0], axis=1)
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = camera.dist
    if initial is None:
        x, y = x0.copy(), y0.copy()
    else:
        g = np.asarray(initial, dtype=np.float64).reshape(-1, 2)
        x, y = g[:, 0].copy(), g[:, 1].copy()
    # radial distortion alone (k1, k2, k3: most calibrations): the other terms of the full
    # model are exact zeros for finite coordinates (a numerator of 1, shifts of 0), so they
    # are skipped, with the same values (about half of the work of an iteration)
    radial = not any((p1, p2, k4, k5, k6, s1, s2, s3, s4))
    for _ in range(iterations):
        r2 = x * x + y * y
        if radial:
            icdist = 1.0 / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
            xn = x0 * icdist
            yn = y0 * icdist
        else:
            icdist = (1 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1 + ((k3 * r2 + k2) * r2 + k1) * r2)
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 * r2
            xn = (x0 - dx) * icdist
            yn = (y0 - dy) * icdist
        # fmax skips NaN (points that have none stay NaN without holding the others back)
        step = max(float(np.fmax.reduce(np.abs(xn - x), initial=0.0)),
                   float(np.fmax.reduce(np.abs(yn - y), initial=0.0)))
        x, y = xn, yn
        if step <= tol:
            break
    return np.stack([x, y], axis=1)


def undistort_image(image: np.ndarray, camera: Camera, interpolation: int | None = None) -> np.ndarray:
    """Remove lens distortion from an image, as ``cv2.undistort(image, K, dist)`` does.

    The output keeps ``camera.K`` as its intrinsics, so ``camera.with_(dist=[])`` describes it.
    """
    import cv2

    if not camera.has_distortion:
        return image.copy()
    if interpolation is None:
        interpolation = cv2.INTER_LINEAR
    map1, map2 = cv2.initUndistortRectifyMap(camera.K, camera.dist_coeffs(), None, camera.K,
                                             (camera.width, camera.height), cv2.CV_32FC1)
    return cv2.remap(image, map1, map2, interpolation)


class Rig(Sequence[Camera]):
    """An ordered list of cameras with unique names.

    Parameters
    ----------
    cameras : iterable of Camera
    source : str, optional
        Where the rig came from (a file path), used in messages.
    """

    def __init__(self, cameras: Iterable[Camera], source: str = ""):
        self.cameras: list[Camera] = list(cameras)
        self.source = str(source)
        seen: set[str] = set()
        for c in self.cameras:
            if not isinstance(c, Camera):
                raise TypeError(f"Rig holds Camera objects, got {type(c).__name__}")
            if c.name in seen:
                raise ValueError(f"{self.source or 'rig'}: camera name {c.name!r} appears twice")
            seen.add(c.name)

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i):
        if isinstance(i, str):
            return self.by_name(i)
        if isinstance(i, slice):
            return Rig(self.cameras[i], self.source)
        return self.cameras[i]

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def by_name(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == str(name):
                return c
        raise KeyError(f"{self.source or 'rig'}: no camera named {name!r} (cameras: {', '.join(self.names)})")

    def subset(self, names: Iterable[str]) -> "Rig":
        return Rig([self.by_name(n) for n in names], self.source)

    def centers(self) -> np.ndarray:
        """(n, 3) camera centres."""
        return np.array([c.center for c in self.cameras]).reshape(-1, 3)

    def __repr__(self) -> str:
        return f"Rig({len(self)} cameras{', from ' + self.source if self.source else ''})"
