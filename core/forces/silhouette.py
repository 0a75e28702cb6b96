"""F_s, the silhouette force (Eq. (4), (5)), after [1].

For each camera ``c`` in ``C_v``: if ``v`` is a contour generator of the projected mesh
silhouette S_m,c (decided by :func:`core.visibility.contour_generators` and passed in) but its
projection ``v'`` is not on the contour of the observed silhouette S_o,c, take the shortest 2D
vector ``w`` from ``v'`` to the observed contour and back-project it to a 3D vector ``d``; then
``f_s(v, c) = (n_v . d) n_v`` and ``F_s(v) = sum_c f_s(v, c)``.

Choices:

* **On the observed contour** means within ``tolerance`` pixels (default 0.75) of it. The
  contour is the inner boundary of the mask (mask pixels with an 8-neighbour outside);
  distances and nearest contour pixels come from :meth:`core.forces.View.contour_at`,
  looked up at the pixel nearest ``v'``. The 2D vector is from ``v'`` itself (sub-pixel) to that
  contour pixel's centre; since the contour pixels are the *inner* boundary, the target is
  moved half a pixel further outwards along ``w`` when ``v'`` is inside S_o,c and half a pixel
  less far when outside, so the pull is to the boundary of the mask (pixel edge), not to the
  centres of its outermost pixels.
* **Back-projection**: ``d`` is the displacement at the vertex's depth ``z`` that moves ``v'``
  by ``w``: ``d = X(v' + w, z) - q_v`` where ``X(u, z)`` is the world point of pixel ``u`` at
  camera depth ``z`` (distortion removed with :func:`core.capture.undistort_points`). It lies
  parallel to the image plane, in world units.
* Only contour generators that the camera also sees (``visible``) get a force from it.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..capture import undistort_points
from ..threads import map_threads
from . import ForceInputError, View
from ..rowops import row_norms

__all__ = ["silhouette_force", "silhouette_offsets"]


def silhouette_offsets(V, view: View, idx, tolerance: float = 0.75):
    """2D offsets to the observed contour and their 3D back-projections for vertices ``idx``.

    Returns
    -------
    w : (k, 2) float64
        Pixels from ``v'`` to the observed contour (zero where already on it or outside the
        image).
    d : (k, 3) float64
        World-space displacement at the vertex's depth.
    """
    idx = np.asarray(idx, np.intp)
    w, d = _offsets(np.asarray(V, np.float64), [view], [idx], tolerance)
    return w, d


def _offsets(V, views, idxs, tolerance):
    """:func:`silhouette_offsets` of several views at once: ``(w, d)`` with the rows of
    ``idxs[0]`` in ``views[0]`` first, then those of the next view, and so on.

    What needs the camera (projection, the contour lookup, undistortion, back-projection)
    is done view by view; the element-wise arithmetic between runs once over all the views'
    rows. Each row gets the same operations as in a view of its own, so the result is the
    same bit for bit. A view's own share is a few hundred contour vertices, where numpy's
    per-call cost is most of the work (see :func:`silhouette_force`)."""
    X = V[np.concatenate(idxs)] if len(idxs) > 1 else V[idxs[0]]
    n_rows = [len(i) for i in idxs]
    cuts = np.cumsum([0] + n_rows)
    uv = np.empty((len(X), 2))
    z = np.empty(len(X))
    Xc0 = np.empty((len(X), 3))
    lim = np.empty((len(X), 2))                    # (W - 1, H - 1) of each row's view
    for view, a, b in zip(views, cuts[:-1], cuts[1:]):
        cam = view.camera
        uv[a:b] = cam.project(X[a:b])
        z[a:b] = cam.depth(X[a:b])
        Xc0[a:b] = cam.to_camera(X[a:b])
        H, W = view.mask.shape
        lim[a:b] = (W - 1, H - 1)
    ok = np.all(np.isfinite(uv), axis=1) & (z > 0)
    px = np.clip(np.rint(np.nan_to_num(uv[:, 0])), 0, lim[:, 0]).astype(np.int64)
    py = np.clip(np.rint(np.nan_to_num(uv[:, 1])), 0, lim[:, 1]).astype(np.int64)
    ok &= ((uv[:, 0] >= -0.5) & (uv[:, 0] <= lim[:, 0] + 0.5)
           & (uv[:, 1] >= -0.5) & (uv[:, 1] <= lim[:, 1] + 0.5))
    near = np.empty((len(X), 2))
    dist = np.empty(len(X), np.float32)
    inside = np.empty(len(X), bool)
    for view, a, b in zip(views, cuts[:-1], cuts[1:]):
        near[a:b], dist[a:b] = view.contour_at(px[a:b], py[a:b])
        inside[a:b] = view.mask[py[a:b], px[a:b]]
    w = near - uv
    L = row_norms(w)
    ok &= np.isfinite(L) & (dist > tolerance)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(L[:, None] > 0, w / L[:, None], 0.0)
    w = w + np.where(inside, 0.5, -0.5)[:, None] * unit
    w[~ok] = 0.0
    # back-project v' + w at depth z
    target = np.where(ok[:, None], uv + w, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        guess = np.where(ok[:, None], Xc0[:, :2] / z[:, None], 0.0)   # v' itself, undistorted
    Xw = np.empty_like(X)
    for view, a, b in zip(views, cuts[:-1], cuts[1:]):
        cam = view.camera
        xn = undistort_points(target[a:b], cam, initial=guess[a:b])
        Xc = np.column_stack([xn * z[a:b, None], z[a:b]])
        Xw[a:b] = (Xc - cam.t) @ cam.R                       # R^T (Xc - t)
    d = np.where(ok[:, None], Xw - X, 0.0)
    return w, d


def silhouette_force(V, normals, views: Sequence[View], contour, visible=None,
                     tolerance: float = 0.75) -> np.ndarray:
    """Eq. (5): ``F_s(v) = sum_{c in C_v} (n_v . d_{v,v'}) n_v`` on contour generators.

    Parameters
    ----------
    V : (n, 3) float64
    normals : (n, 3) float64
        Unit vertex normals (outward).
    views : sequence of View
        The observations at ``t+1`` (masks S_o,c).
    contour : (n, n_views) bool
        Contour generators per camera (:func:`core.visibility.contour_generators`).
    visible : (n, n_views) bool, optional
        C_v; when given, a camera contributes only to vertices it sees.
    tolerance : float
        Pixels within which ``v'`` counts as on the observed contour.

    Returns
    -------
    (n, 3) float64
    """
    V = np.asarray(V, np.float64)
    N = np.asarray(normals, np.float64)
    contour = np.asarray(contour, bool)
    if contour.shape != (len(V), len(views)):
        raise ForceInputError(f"contour generator mask has shape {contour.shape}, expected "
                              f"({len(V)}, {len(views)}) (vertices x views)")
    act = contour if visible is None else contour & np.asarray(visible, bool)
    F = np.zeros_like(V)
    # the views' contour distance transforms (cached on first use) built on the thread pool;
    # once every view has its own, the pool is not called (a call costs ~1 ms for nothing)
    cols = np.flatnonzero(act.any(0))          # the views with a force to give
    map_threads(lambda v: v.contour_lookup,
                [views[c] for c in cols if not views[c].has_cached("contour")])
    # The views' offsets on this thread, their element-wise arithmetic in one pass over all
    # their rows (:func:`_offsets`), summed in view order. A view's work is a few dozen numpy
    # calls on a few hundred contour vertices, held up by per-call costs and the GIL rather
    # than by arithmetic: on the thread pool the 15 views of the scale capture (14,723
    # vertices, 220-400 contour vertices per view) took 15.6 ms per call against 10.0 ms one
    # after the other, and one after the other 7.5 to 10.0 ms against 5.0 to 5.9 ms in one
    # pass (medians of 30 calls, five alternating rounds; the same force bit for bit; ad hoc,
    # one iterate's inputs).
    if not len(cols):
        return F
    idxs = [np.flatnonzero(act[:, c]) for c in cols]
    _, d = _offsets(V, [views[c] for c in cols], idxs, tolerance)
    rows = np.concatenate(idxs)
    f = np.einsum("ij,ij->i", N[rows], d)[:, None] * N[rows]
    a = 0
    for idx in idxs:
        F[idx] += f[a:a + len(idx)]
        a += len(idx)
    return F
