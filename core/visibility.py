"""Depth maps, per-camera visibility C_v and contour generators of a mesh.

Everything here renders the mesh itself with a z-buffer triangle rasteriser written in numpy
(no point splatting: a splatted vertex cloud lets far vertices show through the gaps between
near ones). Conventions are those of :mod:`core.capture` (OpenCV axes and pixel centres).

Choices the paper leaves open, decided here:

* **Depth** is the camera z coordinate of the nearest surface (not the distance along the ray),
  ``+inf`` where no triangle covers the pixel centre.
* **Distortion**: vertices are projected *with* the camera's distortion and triangles are filled
  linearly between the distorted vertex positions. A triangle's straight edges should really
  bend under distortion; for mesh triangles a few pixels wide the error is far below a pixel.
  Depth is interpolated perspective-correctly (``1/z`` is affine in pixel coordinates), which
  is exact without distortion.
* **Near plane**: triangles with a vertex at or behind the camera plane (``z <= near``) are
  dropped, not clipped. Cameras around a performer never have the mesh straddle them.
* **Downscaled renders** (``scale < 1``) sample the mesh at the pixel centres of an image of
  ``round(width * scale) x round(height * scale)`` pixels; pixel ``(x, y)`` of it covers full
  resolution pixel coordinates ``((x + 0.5) / scale - 0.5, (y + 0.5) / scale - 0.5)``.
* **Visibility** C_v (:func:`visible_vertices`): a vertex is seen by a camera when it projects
  into the image in front of the camera, its depth is at most the depth map's at its (nearest)
  pixel plus a tolerance, and (optionally) its normal faces the camera. The tolerance lets an
  occluder nearer than about one edge length in depth go unnoticed, so where two parts of the
  mesh touch (crossing legs), vertices under the other part still count as seen; ``erode``
  (the tracker's ``visibility_erode``) then drops a camera from every vertex within that many
  rings of a vertex the camera faces but the depth test hides (occluded by another part of
  the mesh), so that a vertex's photometric patch, which spans about its 1-ring, does not
  straddle an occluding contour. Vertices next to back faces (the rim of the silhouette) keep
  the camera: eroding from every unseen vertex tracked worse (core.tracker, visibility_erode).
* **Contour generators** (:func:`contour_generators`): a vertex on an edge between a
  front-facing and a back-facing face (the classical definition) whose projection lies within
  ``radius`` pixels of the boundary of the rendered mesh silhouette S_m,c (the paper asks for
  v' on the contour of S_m,c, so interior occluding contours do not count).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .capture import Camera, project_points
from .mesh import _as_F, _as_V, edge_faces, edges, vertex_adjacency
from .threads import map_threads
from .rowops import cross3, repeat_index, row_all, row_norms

__all__ = ["render", "render_depth", "render_depths", "render_face_ids", "mesh_silhouette",
           "visible_vertices",
           "contour_generators", "face_planes", "pixel_coordinates", "image_size"]

_BUDGET = 1 << 21          # candidate pixels per vectorised batch (memory ~ 40 bytes each)


def image_size(camera: Camera, scale: float = 1.0) -> tuple[int, int]:
    """``(height, width)`` of a render of ``camera`` at ``scale``."""
    if not (scale > 0):
        raise ValueError(f"camera {camera.name!r}: render scale must be > 0, got {scale}")
    return max(1, int(round(camera.height * scale))), max(1, int(round(camera.width * scale)))


def pixel_coordinates(uv, camera: Camera, shape) -> np.ndarray:
    """Map full-resolution pixel coordinates ``uv`` (n, 2) to those of a render of ``shape``.

    The scale is read from ``shape`` (``shape[1] / camera.width``); pixel centres are kept at
    integer coordinates in both images.
    """
    h, w = shape[:2]
    sx, sy = w / camera.width, h / camera.height
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)


def _check_shape(camera: Camera, shape):
    h, w = shape[:2]
    sx, sy = w / camera.width, h / camera.height
    if abs(sx - sy) > max(1.0 / camera.width, 1.0 / camera.height) * 1.01:
        raise ValueError(f"camera {camera.name!r}: a {w}x{h} map is not a uniformly scaled "
                         f"render of the {camera.width}x{camera.height} image")


def render(V, F, camera: Camera, scale: float = 1.0, cull_backfaces: bool = False,
           near: float = 1e-9, face_ids: bool = True):
    """Rasterise a triangle mesh into a depth map and a face-index map (z-buffer).

    Scan conversion, vectorised over all triangles at once: every (triangle, pixel row) pair in
    the triangle's bounding box gets the exact span of pixel centres between its left and right
    edges (each widened by 1e-4 px so that pixel centres exactly on a shared edge go to both
    faces and no cracks appear), the spans are expanded into pixels, ``1/z`` is evaluated from
    its plane (perspective-correct) and the nearest face per pixel wins (``np.maximum.at`` on
    ``1/z``).

    Parameters
    ----------
    V : (n, 3) float64
        World vertices.
    F : (m, 3) int32
        Faces.
    camera : Camera
    scale : float
        Render at ``scale`` times the camera's resolution (fewer pixels to fill).
    cull_backfaces : bool
        Skip faces that are clockwise on screen (whose outward normal points away from the
        camera). Gives the same result for a closed, outward-oriented mesh seen from outside
        at about half the cost; wrong for open meshes or inconsistent orientation, so off by
        default.
    near : float
        Faces with a vertex at camera depth ``<= near`` (world units) are dropped.
    face_ids : bool
        False: skip the face-index map (the depth alone costs less) and return None for it.

    Returns
    -------
    depth : (H, W) float32
        Camera z of the nearest surface at each pixel centre, ``inf`` where empty.
    face_ids : (H, W) int32 or None
        Index of the face seen at each pixel, -1 where empty.
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    H, W = image_size(camera, scale)
    depth_inv = np.zeros(H * W, dtype=np.float32)          # 1 / z; 0 = empty (z = inf)
    ids = np.full(H * W, -1, dtype=np.int32) if face_ids else None
    z = camera.depth(V)
    uv = pixel_coordinates(project_points(V, camera), camera, (H, W))
    vok = (z > near) & row_all(np.isfinite(uv))
    f0, f1, f2 = F[:, 0], F[:, 1], F[:, 2]
    fidx = np.flatnonzero(vok[f0] & vok[f1] & vok[f2])
    u, v = uv[:, 0], uv[:, 1]
    x = [u[f[fidx]] for f in (f0, f1, f2)]
    y = [v[f[fidx]] for f in (f0, f1, f2)]
    area2 = (x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])
    # OpenCV axes with y down: a face seen from its outward side is clockwise on screen
    keep = (area2 < 0) if cull_backfaces else (area2 != 0)
    pre = np.flatnonzero(keep)
    fidx, area2 = fidx[pre], area2[pre]
    x = [a[pre] for a in x]
    y = [a[pre] for a in y]
    bx0 = np.maximum(np.ceil(np.minimum(np.minimum(x[0], x[1]), x[2])), 0)
    bx1 = np.minimum(np.floor(np.maximum(np.maximum(x[0], x[1]), x[2])), W - 1)
    by0 = np.maximum(np.ceil(np.minimum(np.minimum(y[0], y[1]), y[2])), 0)
    by1 = np.minimum(np.floor(np.maximum(np.maximum(y[0], y[1]), y[2])), H - 1)
    sel = np.flatnonzero((bx0 <= bx1) & (by0 <= by1))
    if sel.size:
        fidx, area2 = fidx[sel], area2[sel]
        x = [a[sel] for a in x]
        y = [a[sel] for a in y]
        bx0, bx1, by0, by1 = bx0[sel], bx1[sel], by0[sel], by1[sel]
        iz = [1.0 / z[f[fidx]] for f in (f0, f1, f2)]
        # 1/z plane: iz = Az x + Bz y + Cz
        d1x, d1y, d2x, d2y = x[1] - x[0], y[1] - y[0], x[2] - x[0], y[2] - y[0]
        dz1, dz2 = iz[1] - iz[0], iz[2] - iz[0]
        Az = (dz1 * d2y - dz2 * d1y) / area2
        Bz = (d1x * dz2 - d2x * dz1) / area2
        Cz = iz[0] - Az * x[0] - Bz * y[0]
        # each non-horizontal edge bounds the span on the left or on the right:
        # x(y) = m y + c; left when the opposite vertex lies to its right.
        # Horizontal edges bound only y, which the bounding box already does.
        lines = {True: [], False: []}
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            dy = y[j] - y[i]
            flat = dy == 0
            with np.errstate(divide="ignore", invalid="ignore"):
                m = np.where(flat, 0.0, (x[j] - x[i]) / np.where(flat, 1.0, dy))
            c = x[i] - m * y[i]
            left = (x[k] - (m * y[k] + c)) > 0
            lines[True].append((m, np.where(flat | ~left, -np.inf, c - 1e-4)))
            lines[False].append((m, np.where(flat | left, np.inf, c + 1e-4)))
        coef = np.stack([a for side in (True, False) for mc in lines[side] for a in mc]
                        + [bx0, bx1, by0, Az, Bz, Cz], axis=0)
        nrow = (by1 - by0 + 1).astype(np.int64)
        area_box = nrow * (bx1 - bx0 + 1).astype(np.int64)
        cum = np.cumsum(area_box)
        cuts = np.searchsorted(cum, np.arange(_BUDGET, cum[-1] + _BUDGET, _BUDGET), side="right")
        bounds = np.unique(np.concatenate([[0], np.minimum(cuts, len(fidx)), [len(fidx)]]))
        for s0, s1 in zip(bounds[:-1], bounds[1:]):
            if s1 > s0:
                _scan(coef[:, s0:s1], nrow[s0:s1], fidx[s0:s1], W, depth_inv, ids)
    depth = np.full(H * W, np.inf, dtype=np.float32)
    hit = depth_inv > 0
    depth[hit] = 1.0 / depth_inv[hit]
    return depth.reshape(H, W), (ids.reshape(H, W) if face_ids else None)


def _scan(coef, nrow, fidx, W, depth_inv, ids):
    """Scan-convert faces (columns of ``coef``, see :func:`render`) into the flat z-buffer
    (and the face-index map ``ids`` unless it is None)."""
    (mL0, cL0, mL1, cL1, mL2, cL2, mR0, cR0, mR1, cR1, mR2, cR2,
     bx0, bx1, by0, Az, Bz, Cz) = coef
    # (np.repeat would hold the GIL: the cameras are scanned on the thread pool)
    t = repeat_index(nrow)                                           # face of each row
    first = np.cumsum(nrow) - nrow
    y = (by0 - first)[t] + np.arange(len(t))
    lo = np.maximum(np.maximum(mL0[t] * y + cL0[t], mL1[t] * y + cL1[t]), mL2[t] * y + cL2[t])
    hi = np.minimum(np.minimum(mR0[t] * y + cR0[t], mR1[t] * y + cR1[t]), mR2[t] * y + cR2[t])
    xl = np.maximum(np.ceil(lo), bx0[t])
    xr = np.minimum(np.floor(hi), bx1[t])
    cnt = np.maximum(xr - xl + 1, 0).astype(np.int64)
    total = int(cnt.sum())
    if total == 0:
        return
    rows = repeat_index(cnt)
    firstp = np.cumsum(cnt) - cnt
    xs = (xl - firstp)[rows] + np.arange(total)
    ys = y[rows]
    tt = t[rows]
    zi = (Az[tt] * xs + Bz[tt] * ys + Cz[tt]).astype(np.float32)
    pix = ys.astype(np.int64) * W + xs.astype(np.int64)
    np.maximum.at(depth_inv, pix, zi)
    if ids is None:
        return
    win = zi >= depth_inv[pix]
    ids[pix[win]] = fidx[tt[win]]


def render_depth(V, F, camera: Camera, scale: float = 1.0, cull_backfaces: bool = False) -> np.ndarray:
    """Depth map (H, W) float32 of the mesh seen by ``camera``: camera z, ``inf`` where empty.

    See :func:`render` for parameters and the approximations used.

    Examples
    --------
    >>> from elastic_mesh_capture.core.mesh import icosphere
    >>> cam = Camera("c", 64, 48, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]], t=[0, 0, 5])
    >>> V, F = icosphere(3)
    >>> round(float(render_depth(V, F, cam)[24, 32]), 2)      # near the sphere's front, z = 4
    4.0
    """
    return render(V, F, camera, scale, cull_backfaces, face_ids=False)[0]


def render_depths(V, F, cameras: Sequence[Camera], scale: float = 1.0,
                  cull_backfaces: bool = False) -> list:
    """:func:`render_depth` for every camera, the cameras on a thread pool
    (:func:`core.threads.map_threads`), in camera order."""
    return map_threads(lambda c: render_depth(V, F, c, scale, cull_backfaces), list(cameras))


def render_face_ids(V, F, camera: Camera, scale: float = 1.0, cull_backfaces: bool = False) -> np.ndarray:
    """Index (H, W) int32 of the face seen at each pixel, -1 where empty. See :func:`render`."""
    return render(V, F, camera, scale, cull_backfaces)[1]


def mesh_silhouette(V, F, camera: Camera, scale: float = 1.0, cull_backfaces: bool = False) -> np.ndarray:
    """The projected mesh silhouette S_m,c: (H, W) bool, True where the mesh covers the pixel centre."""
    return np.isfinite(render_depth(V, F, camera, scale, cull_backfaces))


def _mean_edge_length(V, F, E=None):
    E = edges(F) if E is None else E
    return float(row_norms(V[E[:, 1]] - V[E[:, 0]]).mean()) if len(E) else 0.0


def _vertex_normals(V, F):
    from .mesh import vertex_normals
    return vertex_normals(V, F)


def visible_vertices(V, F, cameras: Sequence[Camera], depth_maps=None, tolerance: float = 1.0,
                     scale: float = 1.0, min_cos: float | None = 0.0, normals=None,
                     cull_backfaces: bool = False, erode: int = 0, adjacency=None,
                     edges_=None) -> np.ndarray:
    """Which cameras see each vertex: the sets C_v as an (n, n_cams) boolean matrix.

    Vertex ``v`` is visible in camera ``c`` when

    * it is in front of the camera and projects inside the image;
    * its camera depth ``z_v`` satisfies ``z_v <= D_c(p) + tol_v``, where ``D_c`` is the mesh's
      own depth map and ``p`` the pixel nearest the vertex's projection. The tolerance is
      ``tol_v = tolerance * mean_edge_length + z_v / (f * s)``: a fraction of the mesh's own
      scale (its mean edge length; occluders nearer than that in depth are ignored) plus the
      depth a surface tilted at 45 degrees changes over one pixel of the map, which absorbs the
      sampling at pixel centres of a possibly downscaled map (``f`` the focal length in
      pixels, ``s`` the map's scale);
    * if ``min_cos`` is not None, its normal faces the camera:
      ``n_v . (C - q_v) / |C - q_v| >= min_cos`` (0: not back-facing).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int32
    cameras : sequence of Camera (a Rig works)
    depth_maps : sequence of (H, W) arrays, optional
        Depth maps from :func:`render_depth`, one per camera, at any uniform scale; rendered
        at ``scale`` when not given (pass them when several functions share one render).
    tolerance : float
        Depth tolerance in units of the mean edge length (see above).
    scale : float
        Render scale when ``depth_maps`` is not given.
    min_cos : float or None
        Back-face threshold on the cosine between the vertex normal and the direction to the
        camera; None disables the test.
    normals : (n, 3) array, optional
        Vertex normals (default: area-weighted, :func:`core.mesh.vertex_normals`).
    cull_backfaces : bool
        Passed to :func:`render` (safe for closed outward meshes; ~2x faster).
    erode : int
        Rings of erosion on the mesh (default 0: none): after the tests above, camera ``c``
        is dropped from every vertex within ``erode`` edges of a vertex that faces ``c`` but
        fails the depth test (see the module docstring). With ``min_cos=None`` every vertex
        that fails the depth test counts.
    adjacency : (n, n) sparse matrix, optional
        :func:`core.mesh.vertex_adjacency` of ``F``, for ``erode`` (pass it when the topology
        is fixed and the test repeats; built here otherwise).
    edges_ : (k, 2) int array, optional
        :func:`core.mesh.edges` of ``F`` (for the mean edge length), likewise.

    Returns
    -------
    (n, n_cams) bool
    """
    V = _as_V(V)
    F = _as_F(F, len(V))
    cameras = list(cameras)
    if depth_maps is not None and len(depth_maps) != len(cameras):
        raise ValueError(f"{len(depth_maps)} depth maps given for {len(cameras)} cameras")
    if int(erode) < 0:
        raise ValueError(f"erode={erode}: expected 0 or more rings")
    n = len(V)
    out = np.zeros((n, len(cameras)), dtype=bool)
    hidden = np.zeros((n, len(cameras)), dtype=bool)
    base_tol = tolerance * _mean_edge_length(V, F, edges_)
    if min_cos is not None and normals is None:
        normals = _vertex_normals(V, F)
    def one_camera(ci):
        cam = cameras[ci]
        D = render_depth(V, F, cam, scale, cull_backfaces) if depth_maps is None else np.asarray(depth_maps[ci])
        _check_shape(cam, D.shape)
        h, w = D.shape
        z = cam.depth(V)
        uv = pixel_coordinates(project_points(V, cam), cam, D.shape)
        with np.errstate(invalid="ignore"):
            px = np.rint(uv[:, 0])
            py = np.rint(uv[:, 1])
            vis = (z > 0) & (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
        idx = np.flatnonzero(vis)
        s = w / cam.width
        tol = base_tol + z[idx] / (min(cam.fx, cam.fy) * s)
        dmap = D[py[idx].astype(np.int64), px[idx].astype(np.int64)]
        ok = z[idx] <= dmap + tol
        occluded = ~ok                 # behind another part of the mesh
        if min_cos is not None:
            to_cam = cam.center - V[idx]
            cos = np.einsum("ij,ij->i", normals[idx], to_cam) / row_norms(to_cam)
            facing = cos >= min_cos
            ok &= facing
            occluded &= facing         # a back face is hidden by its own side, not occluded
        return idx[ok], idx[occluded]

    # the cameras on the shared thread pool (each fills its own column)
    for ci, (seen, occ) in enumerate(map_threads(one_camera, range(len(cameras)))):
        out[seen, ci] = True
        hidden[occ, ci] = True
    if int(erode) and n:
        A = vertex_adjacency(F, n) if adjacency is None else adjacency
        hid = hidden
        for _ in range(int(erode)):
            hid = hid | (np.asarray(A @ hid.astype(np.float32)) > 0)
        out &= ~hid
    return out


def face_planes(V, F, cross=None):
    """Unnormalised face normals (m, 3) and offsets (m,): a face faces a point ``C`` when
    ``normal . C > offset`` (``offset = normal . a``, ``a`` its first vertex). ``cross``:
    :func:`core.mesh.face_cross` ``(V, F)`` (the normals) when the caller has it."""
    V = _as_V(V)
    F = _as_F(F, len(V))
    a = V[F[:, 0]]
    fn = cross3(V[F[:, 1]] - a, V[F[:, 2]] - a) if cross is None else cross
    return fn, np.einsum("ij,ij->i", fn, a)


def contour_generators(V, F, camera: Camera, depth=None, scale: float = 1.0, radius: float = 1.0,
                       require_contour_edge: bool = True, cull_backfaces: bool = False,
                       topology=None, planes=None) -> np.ndarray:
    """Vertices whose projection lies on the contour of the mesh's own silhouette S_m,c.

    The paper's silhouette force acts on "contour generators", vertices whose projection v'
    lies on the contour of S_m,c. Decided here as both of:

    * the vertex lies on a *contour edge*: an edge between a face whose normal points towards
      the camera centre and one whose normal points away (the classical contour generator of a
      polyhedral surface under perspective; ``require_contour_edge=False`` drops this test);
    * its projection lies within ``radius`` pixels (of the depth map) of the boundary of the
      rendered silhouette ``isfinite(depth)``. This keeps only contour generators on the
      silhouette outline (including the outlines of holes, e.g. between arm and body) and
      rejects hidden ones and interior occluding contours, which do not bound S_m,c.

    The boundary is the band of pixels that are inside with an outside 8-neighbour or outside
    with an inside 8-neighbour; the image border is not a contour.

    Parameters
    ----------
    V, F : mesh
    camera : Camera
    depth : (H, W) array, optional
        The mesh's depth map from :func:`render_depth` (rendered at ``scale`` if not given).
    radius : float
        Distance (pixels of the depth map) from the silhouette boundary band.
    topology : tuple, optional
        ``core.mesh.edge_faces(F)``, computed once per mesh by callers that loop over cameras
        or iterations (the topology never changes during tracking).
    planes : tuple, optional
        :func:`face_planes` ``(V, F)``: the faces' (unnormalised) normals and plane offsets, shared by
        the cameras of one mesh state (the facing test is then one product per camera).

    Returns
    -------
    (n,) bool
    """
    import cv2

    V = _as_V(V)
    F = _as_F(F, len(V))
    D = render_depth(V, F, camera, scale, cull_backfaces) if depth is None else np.asarray(depth)
    _check_shape(camera, D.shape)
    h, w = D.shape
    n = len(V)
    cand = np.ones(n, dtype=bool)
    if require_contour_edge:
        E, faces, _, counts = edge_faces(F) if topology is None else topology
        two = counts == 2
        fn, off = face_planes(V, F) if planes is None else planes
        front = fn @ camera.center > off
        ce = two.copy()
        ce[two] = front[faces[two, 0]] != front[faces[two, 1]]
        cand = np.zeros(n, dtype=bool)
        cand[E[ce].ravel()] = True
    mask = np.isfinite(D).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    band = (cv2.dilate(mask, k) != 0) & (cv2.erode(mask, k) == 0)
    if not band.any():
        return np.zeros(n, dtype=bool)
    r = int(np.floor(radius))
    if r > 0:               # pixels within `radius` of the band (a disc of that radius)
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disc = (xx * xx + yy * yy <= radius * radius).astype(np.uint8)
        band = cv2.dilate(band.astype(np.uint8), disc) != 0
    idx = np.flatnonzero(cand & (camera.depth(V) > 0))
    uv = pixel_coordinates(project_points(V[idx], camera), camera, D.shape)
    px, py = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    inimg = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
    idx, px, py = idx[inimg], px[inimg].astype(np.int64), py[inimg].astype(np.int64)
    out = np.zeros(n, dtype=bool)
    out[idx[band[py, px]]] = True
    return out
