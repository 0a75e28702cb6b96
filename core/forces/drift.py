"""F_d, the drift force along motion-flow lines (Eq. (7)-(9)), and the line potential shared
with the inertia force.

The motion flow (:mod:`core.motion_flow`) gives one line per vertex of the mesh at ``t``,
``l_i`` from ``s_i`` (the vertex at ``t``) to ``e_i`` (where the registration moves it at
``t+1``). Lines are segments ``p(t) = s + t (e - s)``, ``t in [0, 1]``. For a vertex at ``q``:

* ``l_v`` is the line nearest to ``q`` (point-to-segment distance), found with a cKDTree over
  points sampled along every line every ``spacing`` (default: half the median distance between
  neighbouring line starts, i.e. about half an edge), then the exact segment distance to the
  lines of the ``k`` nearest samples (default :data:`NEAREST_SAMPLES`, 4). The true nearest
  line is missed only when ``k`` samples of other lines are nearer than ``spacing / 2`` plus
  the true distance. While a deformation iterates, a vertex keeps its line without a new
  search as long as it has moved less than half the gap between that line's distance and a
  lower bound of every other line's (:meth:`FlowLines.nearest`, ``reuse``), which leaves the
  line provably the nearest.
* ``p`` is the point of ``l_v`` nearest to ``q``, ``t* = clip((q - s).u / |u|^2, 0, 1)``,
  ``u = e - s``.

Potentials (``form``) and their analytic gradients (``P = u u^T / |u|^2``; for ``0 < t* < 1``
``p = s + P (q - s)``, so ``dp/dq = P``; ``q - p`` is orthogonal to ``u``):

``"paper"``, Eq. (8) literally: ``E = |s - p|^2 - |q - p|^2``.
    ``grad |s - p|^2 = 2 P (p - s) = 2 (p - s)`` and ``grad |q - p|^2 = 2 (I - P)(q - p) =
    2 (q - p)``, so ``grad E = 2 (p - s) + 2 (p - q)`` inside the segment. Beyond the end
    (``t* = 1``, ``p = e`` constant) ``grad E = 2 (p - q)``; before the start likewise with
    ``p = s``. The along-line part ``2 (p - s)`` vanishes at the start: a vertex sitting
    exactly on ``s`` -- which is where every vertex is when a frame's deformation begins --
    is a stationary point and gets no force at all.

``"end"`` (the default, the project's choice): ``E = -|e - p|^2 - |q - p|^2``.
    Also largest (zero) at the end of the flow and increasing along it, as the paper asks of
    E_d, but without the stationary start: inside the segment ``grad E = 2 (e - p) + 2 (p - q)
    = 2 (e - q)``; beyond the end likewise ``2 (e - q)``; before the start ``2 (s - q)`` (the
    vertex is first brought back onto the line). So a vertex is pulled to the flow's end,
    everywhere along the flow, with a strength proportional to its distance from it.

Both forces are ``F = grad E`` (Eq. (9): E is maximised), in world units (length); the total
force normalises them anyway.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..rowops import row_min, row_norms, row_sq, scale_rows
from ..threads import map_blocks
from . import ForceInputError

__all__ = ["FlowLines", "nearest_points_on_segments", "line_potential", "nearest_lines", "drift_force",
           "drift_energy", "NEAREST_SAMPLES"]

_FORMS = ("end", "paper")

#: fewest points per block of FlowLines.nearest's parallel search (smaller queries run whole)
_MIN_BLOCK = 2000

#: Samples whose lines are measured exactly in the nearest-line search (``k``). The tree query
#: is most of the search's cost and grows with ``k``. Measured on the scale capture at 14,723
#: vertices, at the first, 13th and 25th iterations of a tracked frame: k = 3, 4, 6 and 8 gave
#: the nearest line of k = 16 for every vertex, k = 2 missed it for 0.01 % of them and k = 1
#: for 1.2 %; the search took 24 ms with k = 4 against 50 ms with k = 8 (one thread). 4 keeps
#: one sample of margin over the smallest exact count.
NEAREST_SAMPLES = 4


def nearest_points_on_segments(q, s, e):
    """Closest points ``p`` (n, 3) on segments ``s -> e`` (row-wise) to points ``q`` and the
    clipped parameters ``t`` (n,) in [0, 1] (0 for degenerate segments)."""
    u = e - s
    uu = np.einsum("ij,ij->i", u, u)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(uu > 0, np.einsum("ij,ij->i", q - s, u) / uu, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return s + t[:, None] * u, t


def line_potential(q, s, e, form: str = "end"):
    """The line potential ``E`` (n,) and its gradient (n, 3) for points ``q`` on their own
    segments ``s -> e`` (all (n, 3), row-wise). See the module docstring for the forms."""
    if form not in _FORMS:
        raise ForceInputError(f"line potential form must be one of {_FORMS}, got {form!r}")
    q, s, e = (np.asarray(a, np.float64) for a in (q, s, e))
    p, t = nearest_points_on_segments(q, s, e)
    u = e - s
    uu = np.einsum("ij,ij->i", u, u)
    before = np.einsum("ij,ij->i", q - s, u) < 0            # unclipped parameter < 0
    qp = q - p
    if form == "paper":
        E = row_sq(s - p) - row_sq(qp)
        inside = (t < 1) & ~before & (uu > 0)
        grad = -2.0 * qp + scale_rows(2.0 * (p - s), inside)
    else:
        E = -row_sq(e - p) - row_sq(qp)
        grad = 2.0 * (e - q)
        grad[before] = 2.0 * (s[before] - q[before])     # np.where's values, row by row
        # a degenerate line (s == e) is a point attractor either way
    return E, grad


def _default_spacing(s):
    if len(s) < 2:
        return 1.0
    d, _ = cKDTree(s).query(s, k=2)
    m = float(np.median(d[:, 1]))
    return 0.5 * m if m > 0 else 1.0


class FlowLines:
    """The lines L of Eq. (7) with a cKDTree over points sampled along them, built once per
    frame and reused by every iteration's nearest-line search.

    Parameters
    ----------
    starts, ends : (N, 3)
    spacing : float, optional
        Sampling step along the lines (world units); see the module docstring.
    """

    def __init__(self, starts, ends, spacing: float | None = None):
        s = np.asarray(starts, np.float64)
        e = np.asarray(ends, np.float64)
        if s.shape != e.shape or s.ndim != 2 or s.shape[1] != 3 or len(s) == 0:
            raise ForceInputError(f"flow lines need matching non-empty (N, 3) starts and ends, "
                                  f"got {s.shape} and {e.shape}")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e))):
            raise ForceInputError("flow lines contain NaN or inf")
        self.starts, self.ends = s, e
        h = _default_spacing(s) if spacing is None else float(spacing)
        L = row_norms(e - s)
        m = np.ceil(L / h).astype(np.int64) + 1             # samples per line, ends included
        line = np.repeat(np.arange(len(s)), m)
        first = np.concatenate([[0], np.cumsum(m)[:-1]])
        j = np.arange(len(line)) - np.repeat(first, m)
        t = np.where(m[line] > 1, j / np.maximum(m[line] - 1, 1), 0.0)
        self.sample_line = line
        self.tree = cKDTree(s[line] + t[:, None] * (e - s)[line])
        # the largest gap between two samples of one line: every point of a line is within
        # half of it of one of the line's samples
        self.sample_gap = float(np.max(L / np.maximum(m - 1, 1)))
        self._held = None      # what nearest(..., reuse=True) last found (see there)

    def nearest(self, q, k: int = NEAREST_SAMPLES, reuse: bool = False) -> np.ndarray:
        """Index (n,) of the line nearest to each point of ``q`` (exact segment distance among
        the lines of the ``k`` nearest samples).

        The points are split into one block per worker thread (:func:`core.threads.map_blocks`),
        each searched whole: the tree query and the segment distances, which are numpy work on
        the block's rows only. Each point's answer does not depend on the split.

        ``reuse=True`` is for querying the same points again as they move (a deformation's
        iterations): the search then keeps, for each point, where it was last searched
        ``q0``, its line and a margin ``m = (D2 - D1) / 2``. ``D1`` is the distance to that
        line, ``D2`` a lower bound of the distance to every other line: the nearest other
        candidate's exact distance, and ``d_k - gap / 2`` for the lines of no candidate
        (their samples are all at least ``d_k``, the k-th sample's distance, away, and every
        point of a line lies within half the largest sample gap of one of its samples).
        While ``|q - q0| < m`` the line is still the exact nearest (distances change by at
        most ``|q - q0|``), so only the points that moved farther, or whose margin was not
        positive (the search's answer not provably exact), are searched again. Where the
        plain search is exact -- all but the points of its documented miss -- the answer
        is the same; exact ties aside, the reused answer is never farther than a fresh
        search's. A call with a different number of points, or ``k``, searches every point.
        What is kept belongs to this object: one deformation's points at a time, from one
        thread at a time.
        """
        q = np.asarray(q, np.float64)
        kk = int(min(k, self.tree.n))
        held = self._held if reuse else None
        todo = None                     # points to search (None: every point)
        if held is not None and held[0].shape == q.shape and held[3] == kk:
            q0, lines, margin = held[:3]
            todo = np.flatnonzero(~((margin > 0) & (row_sq(q - q0) < margin * margin)))
        sub = q if todo is None else q[todo]
        parts = map_blocks(lambda a, b: self._nearest_block(sub[a:b], kk), len(sub), _MIN_BLOCK)
        found = np.concatenate([f for f, _ in parts])
        m = np.concatenate([g for _, g in parts])
        if not reuse:
            return found
        if todo is None:
            q0, lines, margin = q.copy(), found, m
        else:
            q0[todo], lines[todo], margin[todo] = sub, found, m
        self._held = (q0, lines, margin, kk)
        return lines.copy()            # the kept array changes in place at later calls

    def _nearest_block(self, q, kk: int):
        """The nearest lines (n,) and their margins (n,) (see :meth:`nearest`)."""
        dk, idx = self.tree.query(q, k=kk, workers=1)
        dk = np.asarray(dk).reshape(len(q), kk)
        cand = self.sample_line[np.asarray(idx).reshape(len(q), kk)]
        qq = np.repeat(q, kk, axis=0)
        c = cand.ravel()
        p, _ = nearest_points_on_segments(qq, self.starts[c], self.ends[c])
        d2 = row_sq(qq - p).reshape(len(q), kk)
        rows = np.arange(len(q))
        best = np.argmin(d2, axis=1)
        lines = cand[rows, best]
        d1 = np.sqrt(d2[rows, best])
        other = row_min(np.where(cand == lines[:, None], np.inf, d2))
        d_other = np.minimum(np.sqrt(other), dk[:, -1] - 0.5 * self.sample_gap)
        # a hair below half the gap, so that rounding in the distances cannot flip a tie
        return lines, 0.5 * (d_other - d1) * (1.0 - 1e-9) - 1e-12


def nearest_lines(q, starts, ends, spacing: float | None = None,
                  k: int = NEAREST_SAMPLES) -> np.ndarray:
    """Index (n,) of the line of ``starts -> ends`` nearest to each point of ``q``
    (:class:`FlowLines` built and queried once)."""
    return FlowLines(starts, ends, spacing).nearest(q, k)


def drift_force(V, starts, ends, form: str = "end", spacing: float | None = None,
                lines: np.ndarray | None = None, flow_lines: "FlowLines | None" = None,
                dead_zone: float = 0.0, normals=None, reuse_lines: bool = False):
    """Eq. (9): ``F_d(v) = grad E_d(q_v)`` on the nearest flow line.

    Parameters
    ----------
    V : (n, 3) float64
        Current positions ``q_v``.
    starts, ends : (N, 3) float64
        Flow lines ``s_i -> e_i`` (from :mod:`core.motion_flow`).
    form : {"end", "paper"}
        Potential; see the module docstring.
    spacing : float, optional
        Line sampling step for the nearest-line search.
    lines : (n,) int, optional
        Use these line indices instead of searching (e.g. ``arange(n)``: each vertex's own).
    flow_lines : FlowLines, optional
        The same lines with their search tree prebuilt (pass it when iterating).
    reuse_lines : bool
        With ``flow_lines``: search again only the vertices that moved past their margin
        since ``flow_lines`` last searched them (:meth:`FlowLines.nearest`, ``reuse``).
    dead_zone : float
        World units. The motion flow is a geometric registration: it is accurate across the
        surface but uncertain along it (on the sample captures its end points are off by about
        half the motion). Within ``dead_zone`` of its target a vertex feels no drift, so the
        flow guides the large motions while the photometric force places the vertex within the
        flow's uncertainty; the force is ``g * max(0, 1 - dead_zone / |g / 2|)`` (continuous).
        0 is the plain potential.
    normals : (n, 3) float64, optional
        Unit vertex normals. When given, the dead zone applies to the force's tangential part
        only and the normal part is kept whole: the registration's ends lie on the target
        surface to a fraction of its spacing (what is uncertain is where along it), so the
        pull across the surface is trusted at every distance. (Keeping only the inward part
        whole, the hull being an upper bound of the shape, was tried and tracked worse on
        both the small kimono and crossing captures.)

    Returns
    -------
    F : (n, 3) float64
    lines : (n,) int
        The line ``l_v`` used for each vertex.
    """
    V = np.asarray(V, np.float64)
    s = np.asarray(starts, np.float64)
    e = np.asarray(ends, np.float64)
    if lines is None:
        if flow_lines is not None:
            lines = flow_lines.nearest(V, reuse=reuse_lines)
        else:
            lines = FlowLines(s, e, spacing).nearest(V)
    lines = np.asarray(lines, np.int64)
    _, g = line_potential(V, s[lines], e[lines], form)
    if dead_zone > 0:
        gn = None
        if normals is not None:
            nrm = np.asarray(normals, np.float64)
            gn = scale_rows(nrm, np.einsum("ij,ij->i", g, nrm))
            g = g - gn
        d = 0.5 * row_norms(g)
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(d > dead_zone, 1.0 - dead_zone / d, 0.0)
        g = scale_rows(g, f)
        if gn is not None:
            g = g + gn
    return g, lines


def drift_energy(V, starts, ends, lines, form: str = "end") -> np.ndarray:
    """E_d (n,) (Eq. (8) for ``form="paper"``) on the given lines."""
    s = np.asarray(starts, np.float64)[lines]
    e = np.asarray(ends, np.float64)[lines]
    return line_potential(np.asarray(V, np.float64), s, e, form)[0]
