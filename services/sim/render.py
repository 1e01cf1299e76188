"""The simulated camera: an equirectangular band of the scene, and what it shows.

:func:`render_band` draws what the camera service would publish: a
``height`` x ``width`` RGB band (default 500 x 2000, rows 250–749 of a
2000 x 1000 panorama) in the design's conventions (docs/design.md):

* column ``u`` faces robot-relative yaw ψ(u) = π − 2π(u + 0.5)/W
  (:func:`common.sectors.column_yaw`): the centre looks forward, ``u`` grows
  clockwise, to the robot's right, and the seam at the edges looks behind;
* the panorama is W/2 rows for 180°, so a row spans 2π/W rad and band row
  ``j`` looks at latitude lat(j) = 2π(H/2 − j − 0.5)/W: the band is centred
  on the horizon (±45° for 2000 x 500).

Per column one ray leaves the camera (at ``robot.camera_height_m``, above
the base centre) along the column's world yaw. It meets the room's wall and
the footprints of the objects and their supports; a box the ray crosses is,
in the column's vertical plane, a rectangle [t_near, t_far] x [z0, z1], so
its rows run between the extreme angles of that rectangle's corners — the
front face, plus the top face where the camera looks down on it (a table) or
the bottom face where it looks up (a shelf above the camera). Boxes are
painted back to front over the background (ceiling, wall from 0 to
``wall_height_m``, floor); the floor takes the colour of the region its
point lies in. Shading: darker with distance, faces lit by how squarely the
ray meets them (so box corners and wall corners show as edges), top faces
brighter, bottom faces darker, and a fixed fine grain so surfaces are not
flat fills.

Order of painting, exactly: boxes whose footprints do not overlap are met in
disjoint intervals along a ray, so the nearer one is painted later; boxes
that overlap (an object and its support, a TV on a table) form a *stack*
whose members are vertically disjoint, and within a stack the one whose
heights are nearer the camera's is painted later (it is the one in front for
every ray that meets both). Stacks are ordered by the nearest entry of
their members. This is exact for the shapes scenes allow (boxes on the
floor, boxes on boxes); the simplifications are that the camera sits above
the base centre, sees no part of the robot, has no lens model beyond the
ideal equirectangular one, and one ray per column decides what a whole
column shows (no anti-aliasing across columns).

``truth`` (:class:`BandTruth`) is what the band shows: every object with at
least one visible pixel, its visible column runs (a run crossing the seam
has ``stop > W``, as boxes do in ``services/detic/sentences.py``), its
visible rows and distance; per column, the region it looks into (the one
holding the first wall or object point its ray meets at the camera's height,
or else the region whose floor it sees nearest, within :data:`REGION_RANGE_M`):
a camera sees a kitchen in its counter and refrigerator, not only in the
floor beyond 1.2 m that a ±45° band shows; and the pose. The perception
stand-ins turn it into detections and descriptions.

Pure numpy; 13–19 ms per 2000 x 500 band on one core (docs/sim.md).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from common.sectors import column_yaw
from services.sim import geometry as geo
from services.sim.scene import Scene

#: Regions farther than this along a column (its hit point, or its floor) are not reported in ``truth.regions`` (m).
REGION_RANGE_M = 6.0
#: Shading levels per surface colour (a power of two: the level lives in an image's low bits).
LEVEL_BITS = 6
LEVELS = 1 << LEVEL_BITS
#: The level drawn in a surface's own colour; higher levels are brighter, up to LEVELS − 1.
NOMINAL_LEVEL = 40
#: Fine grain added to every pixel, in shading levels (±).
GRAIN_LEVELS = 2
#: Surface ids in the label image; solids follow the regions.
ID_CEILING, ID_WALL, ID_FLOOR, ID_REGION0 = 0, 1, 2, 3


@dataclass(frozen=True)
class VisibleObject:
    """One scene object as a band shows it."""

    #: Index into ``scene.objects``.
    index: int
    #: The detector vocabulary's name (``microwave oven``): what a detector would emit.
    label: str
    #: The scene's label (``microwave_oven``).
    scene_label: str
    #: Visible column runs ``(start, stop)``, stop exclusive, start in [0, W); ``stop > W`` wraps the seam.
    spans: tuple[tuple[int, int], ...]
    #: Visible rows ``(y0, y1)``, y1 exclusive.
    rows: tuple[int, int]
    #: Nearest distance (m, horizontal, from the camera) over the columns where it is visible.
    distance_m: float
    #: Visible pixels.
    pixels: int

    def box(self, width: int) -> tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)`` in band pixels covering every visible run by the shortest arc.

        ``x0`` is in [0, width); ``x1`` may exceed ``width`` when the box
        crosses the seam, the way detections are written.
        """
        x0, x1 = covering_arc(self.spans, width)
        return float(x0), float(self.rows[0]), float(x1), float(self.rows[1])


@dataclass(frozen=True)
class BandTruth:
    """What one rendered band shows (see the module docstring)."""

    #: The robot's pose when the band was rendered: x (m), y (m), yaw (rad).
    pose: tuple[float, float, float]
    width: int
    height: int
    #: Visible objects, largest visible area first.
    objects: tuple[VisibleObject, ...]
    #: Per column, the region it looks into within REGION_RANGE_M (its first wall/object point, else its nearest floor), or "".
    regions: tuple[str, ...]
    #: The region the robot stands in, or "".
    robot_region: str

    def labels(self) -> list[str]:
        return [o.label for o in self.objects]

    def find(self, label: str) -> VisibleObject | None:
        """The visible object with this vocabulary or scene label, largest first; None if none shows."""
        for o in self.objects:
            if label in (o.label, o.scene_label):
                return o
        return None


def circular_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True in a circular 1-D mask as ``(start, stop)``; a run over the seam has ``stop > len``."""
    m = np.asarray(mask, dtype=bool)
    n = len(m)
    if n == 0 or not m.any():
        return []
    if m.all():
        return [(0, n)]
    edges = np.diff(np.concatenate(([0], m.view(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    runs = [(int(a), int(b)) for a, b in zip(starts, stops)]
    if m[0] and m[-1]:  # the first and last runs are one run over the seam
        first = runs.pop(0)
        last = runs.pop()
        runs.append((last[0], n + first[1]))
    return runs


def covering_arc(spans: Sequence[tuple[int, int]], width: int) -> tuple[int, int]:
    """The shortest ``(x0, x1)`` arc covering circular ``spans``: x0 in [0, width), x1 ≤ x0 + width.

    It leaves out the widest run of uncovered columns (going round the
    circle), so two runs on either side of the seam give one box across it.
    """
    if not spans:
        return 0, 0
    covered = np.zeros(width, dtype=bool)
    for a, b in spans:
        covered[np.arange(a, b) % width] = True
    gaps = circular_runs(~covered)
    if not gaps:
        return 0, width
    g0, g1 = max(gaps, key=lambda g: (g[1] - g[0], -g[0]))
    x0 = g1 % width
    return x0, x0 + width - (g1 - g0)


class BandRenderer:
    """Renders bands of one scene at one size; holds what does not depend on the pose."""

    def __init__(self, scene: Scene, width: int = 2000, height: int = 500) -> None:
        if width < 8 or height < 2 or height > width // 2:
            raise ValueError(f"band {width}x{height}: need width >= 8 and 2 <= height <= width/2")
        self.scene, self.width, self.height = scene, int(width), int(height)
        W, H = self.width, self.height
        h = scene.robot.camera_height_m
        self.camera_height_m = h
        self.psi = np.asarray(column_yaw(np.arange(W), W), dtype=np.float64)
        self.lat = 2 * np.pi * (H / 2 - np.arange(H) - 0.5) / W
        self.rows = np.arange(H, dtype=np.int32)[:, None]
        self.floor_row0 = H // 2  # first row below the horizon (lat < 0)
        floor_lat = -self.lat[self.floor_row0 :]
        self.floor_dist = h / np.tan(floor_lat)  # (F,) m from the camera's foot, far to near
        up_lat = np.maximum(self.lat[: self.floor_row0], 1e-9)
        ceiling_dist = (scene.wall_height_m - h) / np.tan(up_lat)
        self.region_row0 = self.floor_row0 + int(np.searchsorted(-self.floor_dist, -REGION_RANGE_M))
        self.ceiling_level = np.full(H, NOMINAL_LEVEL, np.int16)
        self.ceiling_level[: self.floor_row0] = _levels(1.0 * _distance_factor(ceiling_dist))
        self.floor_level = _levels(0.9 * _distance_factor(self.floor_dist))

        solids = scene.solids
        self.n_regions = len(scene.regions)
        self.id_solid0 = ID_REGION0 + self.n_regions
        self.centers = np.array([s.center for s in solids], np.float64).reshape(-1, 2)
        self.halves = np.array([s.half_size for s in solids], np.float64).reshape(-1, 2)
        self.yaws = np.array([s.yaw for s in solids], np.float64).reshape(-1)
        self.z0 = np.array([s.z0 for s in solids], np.float64)
        self.z1 = np.array([s.z1 for s in solids], np.float64)
        self.is_object = np.array([s.kind == "object" for s in solids], bool)
        self.stack_of, self.draw_pos, self.n_stacks = _stacks(solids, h)
        self.region_edges = [geo.polygon_edges(r.polygon) for r in scene.regions]

        colors = [scene.ceiling_color, scene.wall_color, scene.floor_color]
        colors += [r.color for r in scene.regions] + [s.color for s in solids]
        if len(colors) << LEVEL_BITS > np.iinfo(np.int16).max:  # the label image is int16
            raise ValueError(f"scene {scene.name!r}: {len(colors)} surfaces, at most {np.iinfo(np.int16).max >> LEVEL_BITS}")
        scale = np.arange(LEVELS, dtype=np.float64) / NOMINAL_LEVEL
        lut = np.clip(np.round(np.asarray(colors, np.float64)[:, None, :] * scale[None, :, None]), 0, 255)
        self.lut = np.ascontiguousarray(lut.reshape(-1, 3).astype(np.uint8))  # (id << LEVEL_BITS | level) → RGB
        grain = np.random.default_rng(20240917).integers(-GRAIN_LEVELS, GRAIN_LEVELS + 1, size=(H, W))
        self.grain = grain.astype(np.int16)

    def render(
        self, pose: Sequence[float], *, pixels: bool = True, out: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, BandTruth]:
        """The band at ``pose`` = (x m, y m, yaw rad) and its truth.

        With ``pixels=False`` only the truth is made (the band is None): the
        colour lookup is about half the time of a render, and a consumer of
        the truth alone (the stand-ins in the fast evaluation) never looks at
        the pixels. ``out``, an HxWx3 uint8 C-contiguous array (a
        :class:`~common.messages.FrameBuffer`'s pixels), receives the RGB band
        in place of a new array.
        """
        x, y, yaw = (float(v) for v in pose)
        scene, W, H, h = self.scene, self.width, self.height, self.camera_height_m
        origin = np.array([x, y])
        phi = yaw + self.psi
        dirs = np.stack([np.cos(phi), np.sin(phi)], axis=1)
        cols = np.arange(W)

        # --- walls: the nearest room edge along each column
        t_all = geo.ray_segment_distances(origin, dirs, scene.wall_segments)
        wall_idx = np.argmin(t_all, axis=1)
        t_wall = t_all[cols, wall_idx]
        t_wall = np.where(np.isfinite(t_wall), t_wall, 1e3)  # only outside the room; keep arithmetic finite
        edge = scene.wall_segments[wall_idx, 1] - scene.wall_segments[wall_idx, 0]
        edge /= np.linalg.norm(edge, axis=1, keepdims=True)
        wall_facing = np.abs(dirs[:, 0] * edge[:, 1] - dirs[:, 1] * edge[:, 0])
        wall_val = (ID_WALL << LEVEL_BITS) + _levels((0.6 + 0.4 * wall_facing) * _distance_factor(t_wall))
        rw0 = self._row(np.arctan2(scene.wall_height_m - h, t_wall))
        rw1 = self._row(np.arctan2(-h, t_wall))

        # --- background: ceiling above the wall, floor (or a region's floor) below it
        img = np.empty((H, W), np.int16)
        top = slice(0, self.floor_row0)
        ceiling_val = ((ID_CEILING << LEVEL_BITS) + self.ceiling_level[top])[:, None]
        img[top] = np.where(self.rows[top] < rw0[None, :], ceiling_val, wall_val[None, :])
        floor_ids = self._floor_ids(origin, dirs)
        floor_val = (floor_ids << LEVEL_BITS) + self.floor_level[:, None]
        img[self.floor_row0 :] = np.where(self.rows[self.floor_row0 :] < rw1[None, :], wall_val[None, :], floor_val)

        # --- boxes, back to front
        n_solids = len(self.z0)
        if n_solids:
            t_near, t_far, facing = geo.ray_box_intervals(origin, dirs, self.centers, self.halves, self.yaws)
            hit = (t_near > 1e-6) & (t_near <= t_far) & (t_near < t_wall[:, None])
            r_top, r_bot = self._paint_solids(img, hit, t_near, t_far, facing)
        else:
            t_near = r_top = r_bot = np.zeros((W, 0))
            hit = np.zeros((W, 0), bool)

        rgb = None
        if pixels:  # (H, W, 3) uint8; mode="clip" lets np.take write into ``out`` unbuffered (indices are in range)
            rgb = np.take(self.lut, img + self.grain, axis=0, out=out, mode="clip" if out is not None else "raise")
        t_first = np.minimum(t_wall, np.where(hit, t_near, np.inf).min(axis=1)) if n_solids else t_wall
        looks_at = origin[None, :] + np.minimum(t_first, 1e3)[:, None] * dirs
        truth = self._truth((x, y, yaw), img, hit, t_near, r_top, r_bot, looks_at, t_first)
        return rgb, truth

    # -- pieces

    def _row(self, angle: np.ndarray) -> np.ndarray:
        """First band row whose centre lies at or below ``angle`` (rad), clipped to [0, H]: int32."""
        y = self.height / 2 - angle * self.width / (2 * np.pi)
        return np.clip(np.ceil(y - 0.5), 0, self.height).astype(np.int32)

    def _floor_ids(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Surface id of every floor pixel (rows below the horizon): the first region containing it, else floor.

        Along a column the floor point moves out along the ray as rows rise,
        so a pixel is inside a region when the ray crosses the region's
        boundary an odd number of times *beyond* its point (the crossing-number
        test, cast along the column's own ray: it needs no inside/outside
        decision for the camera's foot, which may stand on a boundary). The
        crossings become row indices, and a cumulative sum over rows counts
        them for every pixel.
        """
        W, F = self.width, self.height - self.floor_row0
        ids = np.full((F, W), ID_FLOOR, np.int16)
        h, W2pi = self.camera_height_m, self.width / (2 * np.pi)
        for k in range(self.n_regions - 1, -1, -1):  # the first listed region wins where they overlap
            t = geo.ray_segment_distances(origin, dirs, self.region_edges[k], half_open=True)  # (W, E)
            col, e = np.nonzero(np.isfinite(t))
            # a crossing at distance t lies beyond the point of floor row j exactly when j >= k(t)
            y = self.height / 2 + np.arctan2(h, t[col, e]) * W2pi
            kk = np.clip(np.ceil(y - 0.5) - self.floor_row0, 0, F).astype(np.intp)
            hist = np.bincount(kk * W + col, minlength=(F + 1) * W)[: F * W].astype(np.int8).reshape(F, W)
            beyond = np.cumsum(hist, axis=0, dtype=np.int8)  # only the parity matters: wrapping is harmless
            np.copyto(ids, np.int16(ID_REGION0 + k), where=(beyond & 1).astype(bool))
        return ids

    def _paint_solids(self, img, hit, t_near, t_far, facing) -> tuple[np.ndarray, np.ndarray]:
        """Paint every box each column meets, farthest first; returns each box's first and end rows ``(W, B)``."""
        W, h = self.width, self.camera_height_m
        dz0, dz1 = self.z0 - h, self.z1 - h  # (B,)
        a_top = np.arctan2(dz1, np.where(dz1 > 0, t_near, t_far))
        a_front_top = np.arctan2(dz1, t_near)
        a_front_bot = np.arctan2(dz0, t_near)
        a_bot = np.arctan2(dz0, np.where(dz0 > 0, t_far, t_near))
        r_top, r_ftop, r_fbot, r_bot = (self._row(a) for a in (a_top, a_front_top, a_front_bot, a_bot))
        dist = _distance_factor(t_near)
        ids = ((self.id_solid0 + np.arange(len(self.z0), dtype=np.int32)) << LEVEL_BITS)[None, :]
        v_front = ids + _levels((0.6 + 0.4 * facing) * dist)
        v_top = ids + _levels(1.15 * dist)
        v_bot = ids + _levels(0.45 * dist)

        # painting key: the stack's nearest entry, then the draw position inside the stack
        tn = np.where(hit, t_near, np.inf)
        stack_min = np.full((W, self.n_stacks), np.inf)
        for s in range(self.n_stacks):
            stack_min[:, s] = tn[:, self.stack_of == s].min(axis=1)
        key = np.where(hit, stack_min[:, self.stack_of] - 1e-7 * self.draw_pos[None, :], np.inf)
        order = np.argsort(key, axis=1, kind="stable")
        n_hit = hit.sum(axis=1)
        cols = np.arange(W)
        for k in range(int(n_hit.max()) - 1, -1, -1):
            valid = n_hit > k
            b = order[:, k]
            rt, rft, rfb, rb = (np.where(valid, r[cols, b], 0) for r in (r_top, r_ftop, r_fbot, r_bot))
            lo, hi = int(rt[valid].min()), int(rb[valid].max())
            if hi <= lo:
                continue
            sub, rows = img[lo:hi], self.rows[lo:hi]
            for start, stop, val in ((rt, rft, v_top), (rft, rfb, v_front), (rfb, rb, v_bot)):
                if not (stop > start).any():
                    continue
                mask = (rows >= start[None, :]) & (rows < stop[None, :])
                np.copyto(sub, val[cols, b].astype(np.int16)[None, :], where=mask)
        return r_top, r_bot

    def _truth(self, pose, img, hit, t_near, r_top, r_bot, looks_at, t_first) -> BandTruth:
        """What the band shows, read back from the painted image inside each object's own rectangle.

        Only the rows and columns an object was painted in can hold its
        pixels, so each visible-area count looks at that block alone, not
        at the whole band.
        """
        W, H = self.width, self.height
        objects: list[VisibleObject] = []
        for s in np.flatnonzero(self.is_object & hit.any(axis=0)):
            code = self.id_solid0 + int(s)
            visible = np.zeros(W, bool)
            rows = np.zeros(H, bool)
            pixels = 0
            for a, b in circular_runs(hit[:, s]):
                for a0, b0 in ((a, min(b, W)), (0, b - W)) if b > W else ((a, b),):
                    if b0 <= a0:
                        continue
                    inside = hit[a0:b0, s]
                    lo, hi = int(r_top[a0:b0, s][inside].min()), int(r_bot[a0:b0, s][inside].max())
                    if hi <= lo:
                        continue
                    block = (img[lo:hi, a0:b0] >> LEVEL_BITS) == code
                    visible[a0:b0] |= block.any(axis=0)
                    rows[lo:hi] |= block.any(axis=1)
                    pixels += int(np.count_nonzero(block))
            if not pixels:
                continue
            row_idx = np.flatnonzero(rows)
            obj_index = self.scene.solids[s].object_index
            o = self.scene.objects[obj_index]
            objects.append(
                VisibleObject(
                    index=obj_index,
                    label=o.vocab_name,
                    scene_label=o.label,
                    spans=tuple(circular_runs(visible)),
                    rows=(int(row_idx[0]), int(row_idx[-1]) + 1),
                    distance_m=float(t_near[visible, s].min()),
                    pixels=pixels,
                )
            )
        objects.sort(key=lambda o: (-o.pixels, o.index))

        regions = [""] * W
        if self.n_regions and self.region_row0 < H:
            floor = img[self.region_row0 :] >> LEVEL_BITS
            is_region = (floor >= ID_REGION0) & (floor < ID_REGION0 + self.n_regions)
            seen = is_region.any(axis=0)
            nearest = len(floor) - 1 - np.argmax(is_region[::-1], axis=0)
            names = [r.name for r in self.scene.regions]
            for u in np.flatnonzero(seen):
                regions[u] = names[int(floor[nearest[u], u]) - ID_REGION0]
        if self.n_regions:  # what a column looks at decides first; the first listed region wins where they overlap
            near = t_first <= REGION_RANGE_M
            for r in reversed(self.scene.regions):
                inside = near & geo.points_in_or_on_polygon(looks_at, r.polygon, tol=0.02)
                for u in np.flatnonzero(inside):
                    regions[u] = r.name
        x, y, _ = pose
        return BandTruth(
            pose=pose,
            width=W,
            height=H,
            objects=tuple(objects),
            regions=tuple(regions),
            robot_region=self.scene.region_at(x, y),
        )


def _distance_factor(d: np.ndarray) -> np.ndarray:
    """Brightness fall-off with distance (m): 1 at the camera, about 0.77 at 6 m."""
    return 1.0 / (1.0 + 0.05 * np.asarray(d, dtype=np.float64))


def _levels(brightness: np.ndarray) -> np.ndarray:
    """Brightness (1 = the surface's own colour) → shading level, leaving room for the grain at both ends."""
    lv = np.rint(NOMINAL_LEVEL * np.asarray(brightness, dtype=np.float64))
    return np.clip(lv, GRAIN_LEVELS, LEVELS - 1 - GRAIN_LEVELS).astype(np.int16)


def _stacks(solids, camera_height_m: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Group boxes whose footprints overlap (they are stacked) and order each stack for painting.

    Returns each solid's stack index, its draw position within the stack
    (0 is painted first) and the number of stacks. Within a stack the box
    whose heights are farther from the camera's is painted first: for any
    ray meeting two vertically disjoint boxes over the same floor, the one
    nearer the camera's height is met first.
    """
    n = len(solids)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i):
            if geo.convex_polygons_overlap(solids[i].corners, solids[j].corners):
                parent[find(i)] = find(j)
    roots = sorted({find(i) for i in range(n)})
    stack_of = np.array([roots.index(find(i)) for i in range(n)], dtype=np.intp)
    gap = np.array([max(0.0, s.z0 - camera_height_m, camera_height_m - s.z1) for s in solids])
    draw_pos = np.zeros(n, dtype=np.float64)
    for s in range(len(roots)):
        members = np.flatnonzero(stack_of == s)
        for pos, i in enumerate(sorted(members, key=lambda i: -gap[i])):
            draw_pos[i] = pos
    return stack_of, draw_pos, len(roots)


@functools.lru_cache(maxsize=8)
def renderer(scene: Scene, width: int = 2000, height: int = 500) -> BandRenderer:
    """A cached :class:`BandRenderer` for ``scene`` at this size (scenes hash by identity)."""
    return BandRenderer(scene, width, height)


def render_band(scene: Scene, pose: Sequence[float], width: int = 2000, height: int = 500) -> tuple[np.ndarray, BandTruth]:
    """The ``height`` x ``width`` RGB band (uint8) seen from ``pose`` = (x, y, yaw), and its truth."""
    return renderer(scene, width, height).render(pose)
