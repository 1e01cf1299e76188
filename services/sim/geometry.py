"""Planar geometry for the simulator: polygons, oriented boxes, rays and circles.

Pure numpy, no scene and no state. Everything is in the world plane, metres
and radians, REP-103 (x forward, y left, yaw counter-clockwise). Shapes are
plain arrays:

* a polygon is ``(N, 2)``, its corners in order (counter-clockwise for the
  room), closed implicitly (the last corner joins the first);
* segments are ``(S, 2, 2)``: ``segments[s, 0]`` → ``segments[s, 1]``;
* an oriented box is its centre ``(2,)``, half sizes ``(2,)`` along its own
  axes, and its yaw (rad) — the footprint of a scene object.

The functions the renderer and the laser call once per frame (ray casting,
box slabs) take many rays against many shapes at once and return ``(R, S)``
arrays, so a frame costs a handful of numpy operations rather than a Python
loop per column.
"""

from __future__ import annotations

import math

import numpy as np

#: Distances below this count as touching (m): scene files give centimetres, not nanometres.
EPS_M = 1e-9


def as_points(points: np.ndarray | list, name: str = "points") -> np.ndarray:
    """``points`` as a float64 ``(N, 2)`` array; raises ValueError on any other shape."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {arr.shape}")
    return arr


def polygon_edges(polygon: np.ndarray) -> np.ndarray:
    """The closed polygon's edges as segments ``(N, 2, 2)``: corner i → corner i + 1 (mod N)."""
    poly = as_points(polygon, "polygon")
    return np.stack([poly, np.roll(poly, -1, axis=0)], axis=1)


def signed_area(polygon: np.ndarray) -> float:
    """Shoelace area (m²): positive when the corners run counter-clockwise."""
    poly = as_points(polygon, "polygon")
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def segments_cross(a: np.ndarray, b: np.ndarray, tol: float = EPS_M) -> bool:
    """Whether segments ``a`` and ``b`` (each ``(2, 2)``) share a point.

    Touching counts (an endpoint on the other segment, collinear overlap):
    this is the test for a polygon that is not simple.
    """
    p, r = a[0], a[1] - a[0]
    q, s = b[0], b[1] - b[0]
    denom = _cross(r[0], r[1], s[0], s[1])
    qp = q - p
    if abs(denom) <= tol * max(1.0, np.hypot(*r) * np.hypot(*s)):
        if abs(_cross(qp[0], qp[1], r[0], r[1])) > tol * max(1.0, np.hypot(*r)):
            return False  # parallel, apart
        rr = float(np.dot(r, r))
        if rr <= tol * tol:  # a is a point
            return point_segment_distance(p, b) <= tol
        t0 = float(np.dot(qp, r)) / rr
        t1 = t0 + float(np.dot(s, r)) / rr
        return max(t0, t1) >= -tol and min(t0, t1) <= 1.0 + tol  # collinear: do the intervals meet?
    t = _cross(qp[0], qp[1], s[0], s[1]) / denom
    u = _cross(qp[0], qp[1], r[0], r[1]) / denom
    return -tol <= t <= 1.0 + tol and -tol <= u <= 1.0 + tol


def segments_cross_properly(a: np.ndarray, b: np.ndarray, tol: float = 1e-7) -> bool:
    """Whether ``a`` and ``b`` cross at a point inside both (not merely touching or collinear).

    The test for a footprint edge that passes through a wall: a bookcase
    standing against the wall shares a line with it, which is allowed.
    """
    p, r = a[0], a[1] - a[0]
    q, s = b[0], b[1] - b[0]
    denom = _cross(r[0], r[1], s[0], s[1])
    if abs(denom) <= 1e-12:
        return False
    qp = q - p
    t = _cross(qp[0], qp[1], s[0], s[1]) / denom
    u = _cross(qp[0], qp[1], r[0], r[1]) / denom
    return tol < t < 1.0 - tol and tol < u < 1.0 - tol


def polygon_problem(polygon: np.ndarray) -> str:
    """Why ``polygon`` is not a simple polygon, or ``""`` when it is.

    Simple: at least 3 corners, no zero-length edge, non-zero area, and no
    two edges meeting except neighbours at their shared corner. O(N²), run
    once at scene load.
    """
    poly = as_points(polygon, "polygon")
    n = len(poly)
    if n < 3:
        return f"needs at least 3 corners, got {n}"
    edges = polygon_edges(poly)
    lengths = np.hypot(*(edges[:, 1] - edges[:, 0]).T)
    if (lengths <= EPS_M).any():
        i = int(np.flatnonzero(lengths <= EPS_M)[0])
        return f"corners {i} and {(i + 1) % n} coincide"
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                # neighbours share a corner; they may only meet there (folding back counts as a crossing)
                a, b = edges[i], edges[j]
                shared = a[1] if j == i + 1 else a[0]
                ta = a[0] if j == i + 1 else a[1]
                tb = b[1] if j == i + 1 else b[0]
                u, v = ta - shared, tb - shared
                if abs(_cross(u[0], u[1], v[0], v[1])) <= 1e-12 * max(1.0, np.dot(u, u)) and np.dot(u, v) > 0:
                    return f"edges {i} and {j} fold back on each other"
                continue
            if segments_cross(edges[i], edges[j]):
                return f"edges {i} and {j} cross (edge k joins corner k to corner k+1)"
    if abs(signed_area(poly)) <= EPS_M:
        return "has zero area"
    return ""


def point_segment_distance(point: np.ndarray, segment: np.ndarray) -> float:
    """Distance (m) from one point to one segment."""
    return float(point_segment_distances(np.asarray(point, float)[None, :], np.asarray(segment, float)[None])[0, 0])


def point_segment_distances(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (m) from every point ``(M, 2)`` to every segment ``(S, 2, 2)``: shape ``(M, S)``."""
    pts = as_points(points)
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    a = seg[:, 0][None]  # (1, S, 2)
    ab = (seg[:, 1] - seg[:, 0])[None]
    ap = pts[:, None, :] - a  # (M, S, 2)
    denom = np.maximum((ab * ab).sum(-1), 1e-300)
    t = np.clip((ap * ab).sum(-1) / denom, 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.hypot(d[..., 0], d[..., 1])


def points_in_polygon(points: np.ndarray, polygon: np.ndarray, edges: np.ndarray | None = None) -> np.ndarray:
    """Whether each point ``(M, 2)`` lies strictly inside ``polygon`` (crossing number), shape ``(M,)``.

    Points on the boundary may come out either way; callers that need the
    boundary to count test :func:`point_segment_distances` as well.
    ``edges``: the polygon's :func:`polygon_edges`, for a caller that keeps them.
    """
    pts = as_points(points)
    edges = polygon_edges(polygon) if edges is None else edges
    x0, y0 = edges[:, 0, 0][None], edges[:, 0, 1][None]
    x1, y1 = edges[:, 1, 0][None], edges[:, 1, 1][None]
    px, py = pts[:, 0:1], pts[:, 1:2]
    straddles = (y0 > py) != (y1 > py)  # half-open: a vertex is counted on one side only
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    crossings = straddles & (px < x_at)
    return (crossings.sum(axis=1) % 2) == 1


def points_in_or_on_polygon(points: np.ndarray, polygon: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Like :func:`points_in_polygon`, but a point within ``tol`` of the boundary counts as inside."""
    pts = as_points(points)
    on = point_segment_distances(pts, polygon_edges(polygon)).min(axis=1) <= tol
    return on | points_in_polygon(pts, polygon)


def polygon_inside(inner: np.ndarray, outer: np.ndarray) -> tuple[bool, str]:
    """Whether polygon ``inner`` lies within ``outer`` (touching the boundary allowed), and why not.

    Holds when every corner of ``inner`` is inside or on ``outer``, no edge of
    one properly crosses an edge of the other, and no corner of ``outer``
    lies strictly inside ``inner`` (a wall corner poking into a footprint),
    which together cover non-convex rooms such as one with a partition.
    """
    inner, outer = as_points(inner), as_points(outer)
    inside = points_in_or_on_polygon(inner, outer)
    if not inside.all():
        x, y = inner[int(np.flatnonzero(~inside)[0])]
        return False, f"its corner ({x:.3f}, {y:.3f}) is outside the room"
    for a in polygon_edges(inner):
        for b in polygon_edges(outer):
            if segments_cross_properly(a, b):
                return False, "an edge of it crosses a wall"
    poking = points_in_polygon(outer, inner) & (point_segment_distances(outer, polygon_edges(inner)).min(axis=1) > 1e-7)
    if poking.any():
        x, y = outer[int(np.flatnonzero(poking)[0])]
        return False, f"the room's corner ({x:.3f}, {y:.3f}) is inside it"
    return True, ""


def rotation(yaw_rad: float) -> np.ndarray:
    """The 2x2 matrix turning body-frame vectors into world-frame ones."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def box_corners(center: np.ndarray, size_xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The four corners ``(4, 2)`` of an oriented box, counter-clockwise; ``size_xy`` is full lengths (m)."""
    hx, hy = 0.5 * float(size_xy[0]), 0.5 * float(size_xy[1])
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ rotation(yaw_rad).T + np.asarray(center, dtype=np.float64)


def convex_polygons_overlap(a: np.ndarray, b: np.ndarray, tol: float = 1e-7) -> bool:
    """Whether two convex polygons share interior area (separating-axis test; touching is not overlap)."""
    a, b = as_points(a), as_points(b)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        pa, pb = a @ normals.T, b @ normals.T  # (Na, E), (Nb, E)
        gap = np.maximum(pb.min(0) - pa.max(0), pa.min(0) - pb.max(0))
        if (gap >= -tol).any():
            return False
    return True


def ray_directions(angles_rad: np.ndarray) -> np.ndarray:
    """Unit vectors ``(R, 2)`` for world angles ``(R,)``."""
    a = np.asarray(angles_rad, dtype=np.float64)
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def ray_segment_distances(
    origin: np.ndarray, directions: np.ndarray, segments: np.ndarray, *, half_open: bool = False
) -> np.ndarray:
    """Distance (m) along each unit ray ``(R, 2)`` from ``origin`` to each segment ``(S, 2, 2)``: ``(R, S)``.

    ``inf`` where a ray misses a segment, runs parallel to it, or would meet
    it behind the origin. Solves origin + t·d = p + s·e with t > 0 and
    s in [0, 1] by 2-D cross products; with ``half_open`` s in [0, 1), so a
    ray through a polygon's corner crosses one of its two edges, not both
    (what a parity count of crossings needs).
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 2)
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    p, e = seg[:, 0], seg[:, 1] - seg[:, 0]
    w = p - o  # (S, 2)
    dx, dy = d[:, 0:1], d[:, 1:2]
    denom = dx * e[:, 1] - dy * e[:, 0]  # cross(d, e): (R, S)
    t_num = w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]  # cross(w, e): (S,)
    s_num = w[:, 0] * dy - w[:, 1] * dx  # cross(w, d): (R, S)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = t_num / denom
        s = s_num / denom
    upper = (s < 1.0) if half_open else (s <= 1.0 + 1e-12)
    ok = (np.abs(denom) > 1e-12) & (t > EPS_M) & (s >= (0.0 if half_open else -1e-12)) & upper
    return np.where(ok, t, np.inf)


def cast_rays(
    origin: np.ndarray, angles_rad: np.ndarray, segments: np.ndarray, max_range_m: float = math.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of each ray: distances ``(R,)`` (``inf`` for none within ``max_range_m``) and segment index (−1)."""
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    angles = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    if len(seg) == 0:
        return np.full(angles.shape, np.inf), np.full(angles.shape, -1, dtype=np.intp)
    t = ray_segment_distances(origin, ray_directions(angles), seg)
    index = np.argmin(t, axis=1)
    dist = t[np.arange(len(t)), index]
    miss = ~(dist <= max_range_m)
    return np.where(miss, np.inf, dist), np.where(miss, -1, index)


def ray_box_intervals(
    origin: np.ndarray, directions: np.ndarray, centers: np.ndarray, half_sizes: np.ndarray, yaws_rad: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each unit ray ``(R, 2)`` enters and leaves each oriented box ``(B,)``: slab method.

    Returns ``t_near``, ``t_far`` (m along the ray, ``(R, B)``; the ray
    misses where ``t_near > t_far`` or ``t_far <= 0``) and ``facing`` ∈ [0, 1],
    the |cosine| between the ray and the normal of the face it enters, which
    the renderer uses for shading. The ray is turned into each box's own
    frame, where the box is two slabs |x| ≤ hx, |y| ≤ hy.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(half_sizes, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaws_rad, dtype=np.float64).reshape(-1)
    cos, sin = np.cos(yaw), np.sin(yaw)
    rel = o[None, :] - c  # (B, 2) origin relative to each centre
    ox = rel[:, 0] * cos + rel[:, 1] * sin  # rotate by −yaw: (B,)
    oy = -rel[:, 0] * sin + rel[:, 1] * cos
    dx = d[:, 0:1] * cos + d[:, 1:2] * sin  # (R, B)
    dy = -d[:, 0:1] * sin + d[:, 1:2] * cos
    # A direction exactly along an axis would give 0/0 on a slab's boundary; nudge it.
    dx = np.where(np.abs(dx) < 1e-12, 1e-12, dx)
    dy = np.where(np.abs(dy) < 1e-12, 1e-12, dy)
    inv_x, inv_y = 1.0 / dx, 1.0 / dy
    tx1, tx2 = (-h[:, 0] - ox) * inv_x, (h[:, 0] - ox) * inv_x
    ty1, ty2 = (-h[:, 1] - oy) * inv_y, (h[:, 1] - oy) * inv_y
    tx_near, tx_far = np.minimum(tx1, tx2), np.maximum(tx1, tx2)
    ty_near, ty_far = np.minimum(ty1, ty2), np.maximum(ty1, ty2)
    t_near = np.maximum(tx_near, ty_near)
    t_far = np.minimum(tx_far, ty_far)
    facing = np.where(tx_near >= ty_near, np.abs(dx), np.abs(dy))
    return t_near, t_far, np.minimum(facing, 1.0)


def box_signed_distances(
    points: np.ndarray, centers: np.ndarray, half_sizes: np.ndarray, yaws_rad: np.ndarray
) -> np.ndarray:
    """Signed distance (m) from each point ``(M, 2)`` to each oriented box ``(B,)``: ``(M, B)``, negative inside."""
    pts = as_points(points)
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(half_sizes, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaws_rad, dtype=np.float64).reshape(-1)
    cos, sin = np.cos(yaw), np.sin(yaw)
    rel = pts[:, None, :] - c[None]  # (M, B, 2)
    lx = rel[..., 0] * cos + rel[..., 1] * sin
    ly = -rel[..., 0] * sin + rel[..., 1] * cos
    qx, qy = np.abs(lx) - h[:, 0], np.abs(ly) - h[:, 1]
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    inside = np.minimum(np.maximum(qx, qy), 0.0)
    return outside + inside
