"""Geometry of the open scene types (rural, curve, intersection, tunnel) and its exact ray casting.

The canyon's conventions hold (x right, y down, z forward; a ray's parameter t is its z-depth in
the camera frame). The road's centre line bends: x_c(z) is piecewise quadratic in z (pieces of
constant curvature), and the ground is piecewise planar, y = g(z) piecewise linear (slopes); a
point's road coordinate is its x-offset ℓ = x − x_c(z) from the centre line. Primitives, each
intersected in closed form for all pixels at once, so that the depth is exact:

* the ground pieces (planes y = g_j + s_j (z − z_j) on their z interval), classified into road,
  sidewalk, gravel, grass and field by ℓ after the cast;
* *laterals*: vertical surfaces at a fixed offset ℓ = X that follow the bends (tree lines, guard
  rails, tunnel walls), a quadratic in t on each centre-line piece, between a bottom and a
  (possibly noisy) top above the ground;
* planes across the road: tunnel portals (with their opening), tunnel ceilings, the backdrop
  hills closing the view;
* boxes turned about the vertical (trees, poles, buildings, vehicles), slab-tested in their own
  frame inside their projected screen rectangle, as the canyon's boxes.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from physdepth.data.synth.render import value_noise
from physdepth.data.synth.scene import (CAR, POLE, ROAD, SIDEWALK, SKY, Hits, _Best, camera_rays, rect_pixels,
                                        screen_rects, slab_distances)

# material ids beyond the canyon's SKY … POLE (0–6)
GRASS, FIELD, GRAVEL, TREE, TRUNK, HEDGE, TREELINE, HILLS, RAIL, POST, BUILDING, WALL, CEILING, \
    PORTAL, SIGNAL, GROUND = range(7, 23)
FAR = 600.0                      # m: road-side surfaces beyond this are not tested


@dataclass
class Lateral:
    """A vertical surface at x-offset ``offset`` from the centre line on the z intervals
    ``spans`` ((k, 2), sorted, disjoint), from ``bottom`` to ``top`` metres above the ground;
    ``top_noise`` metres of smooth noise (feature size ``top_scale`` m along z) make a tree
    line's crown edge."""
    offset: float
    spans: np.ndarray
    bottom: float
    top: float
    mat: int
    top_noise: float = 0.0
    top_scale: float = 12.0

    @property
    def z0(self) -> float:
        return float(self.spans[0, 0])

    @property
    def z1(self) -> float:
        return float(self.spans[-1, 1])

    def covers(self, z: np.ndarray) -> np.ndarray:
        """Whether each z lies on one of the spans."""
        k = np.searchsorted(self.spans[:, 0], z, side="right") - 1
        return (k >= 0) & (z < self.spans[np.maximum(k, 0), 1])

    def top_at(self, z: np.ndarray) -> np.ndarray:
        """Height of the top above the ground at z."""
        if self.top_noise == 0:
            return np.full(np.shape(z), self.top)
        return self.top + self.top_noise * (2.0 * value_noise(z, np.full(np.shape(z), self.offset), self.top_scale) - 1.0)


def lateral(offset: float, spans, bottom: float, top: float, mat: int, top_noise: float = 0.0,
            top_scale: float = 12.0) -> Lateral | None:
    """A Lateral on ``spans`` [(z0, z1), ...]; None when there is no span."""
    spans = np.array([sp for sp in spans if sp[1] > sp[0]], dtype=np.float64).reshape(-1, 2)
    if len(spans) == 0:
        return None
    return Lateral(offset, spans[np.argsort(spans[:, 0])], bottom, top, mat, top_noise, top_scale)


@dataclass
class Portal:
    """A wall across the road at z (facing the camera), ``extent`` m to each side and ``top`` m
    high, with an opening ``half`` m to each side of the centre line and ``height`` m high."""
    z: float
    half: float
    height: float
    extent: float
    top: float


@dataclass
class Ceiling:
    """A horizontal ceiling ``height`` m above the (flat) ground, |ℓ| < half, z in [z0, z1)."""
    z0: float
    z1: float
    half: float
    height: float


@dataclass
class Vehicle:
    """A vehicle driving along the road: x-offset ``offset``, front-to-back centre at z0 at time
    0, ``speed`` m/s along +z (negative: oncoming). A speed of 0 is a parked or queued car
    (static); ``cross`` vehicles drive along x across an intersection at z = z0 from x = offset."""
    offset: float
    z0: float
    speed: float
    length: float
    width: float
    height: float
    colour: np.ndarray
    tail: bool = True
    head: bool = True
    cross: bool = False


@dataclass
class OBoxes:
    """Boxes turned by ``yaw`` about the vertical: centre (N, 3), half extents (N, 3) in their
    own frame (x across, y down, z along ``yaw``'s forward), material ``kind``, ``colour``,
    ``tex`` (building id for BUILDING, else −1), vehicle lights (``tail`` on the −z face,
    ``head`` on the +z face) and whether the box ``moving``."""
    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    kind: np.ndarray
    colour: np.ndarray
    tex: np.ndarray
    tail: np.ndarray
    head: np.ndarray
    moving: np.ndarray

    def __len__(self) -> int:
        return len(self.centre)

    @staticmethod
    def empty() -> "OBoxes":
        z3 = np.zeros((0, 3))
        return OBoxes(z3, z3, np.zeros(0), np.zeros(0, np.int8), z3.astype(np.float32), np.zeros(0, np.int64),
                      np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, bool))

    @staticmethod
    def concat(parts: list["OBoxes"]) -> "OBoxes":
        parts = [p for p in parts if len(p)]
        if not parts:
            return OBoxes.empty()
        return OBoxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("centre", "half", "yaw", "kind", "colour", "tex", "tail", "head", "moving")))


@dataclass
class World:
    """One open scene: the road's centre line and ground, its cross section, what stands along
    it, its lights and traffic. Facade tables (``colour``, ``height``, ``win_period``,
    ``lit_frac``) are per building id, as the canyon's (render._facade_texture reads them)."""
    kind: str
    cl_z: np.ndarray           # (n+1,) knots of the centre line's pieces
    cl_abc: np.ndarray         # (n, 3): x_c = a + b u + c u², u = z − knot
    gr_z: np.ndarray           # ground knots (m,) and heights y (m,), linear between, flat beyond
    gr_y: np.ndarray
    road_half: float
    lane_w: float
    lanes: int                 # per direction
    centre_line: str           # "dashed" | "double" | "none"
    shoulder: float            # gravel beyond the road edge (m)
    verge: float               # grass beyond the shoulder (m), then fields (``fields``) or grass
    fields: bool
    sidewalk: float            # urban: a sidewalk of this width beyond the road edge
    cross: tuple[float, float] | None      # intersection: (z of the cross road's axis, half width)
    laterals: list[Lateral]
    portals: list[Portal]
    ceilings: list[Ceiling]
    backdrop: tuple[float, float, float]   # (z, height, noise amplitude) of the hills closing the view
    boxes: OBoxes                          # static boxes
    traffic: list[Vehicle]
    lamps: np.ndarray                      # (L, 3) street lamps, lit by the condition (night)
    own_lamps: list[tuple[np.ndarray, np.ndarray]]   # [(positions (M, 3), RGB intensity (3,))]: always lit
    tunnel: tuple[float, float, float, float] | None  # (z_in, z_out, half, height): no daylight inside
    sun_dir: np.ndarray
    tex_offset: np.ndarray
    colour: np.ndarray
    height: np.ndarray
    win_period: np.ndarray
    lit_frac: np.ndarray
    field_colour: np.ndarray = field(default_factory=lambda: np.array([0.30, 0.27, 0.16], np.float32))
    grass_colour: np.ndarray = field(default_factory=lambda: np.array([0.16, 0.26, 0.09], np.float32))
    lights_always: bool = False            # vehicles drive with lights on (tunnels)
    ego_offset: float = 1.9                # the camera's lane: its x-offset from the centre line
    signals: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))   # (x, y, z, red?) traffic lights

    # ----------------------------------------------------------------- road coordinates
    def _piece(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(self.cl_z, z, side="right") - 1, 0, len(self.cl_abc) - 1)
        return i, z - self.cl_z[i]

    def centre_x(self, z: np.ndarray) -> np.ndarray:
        """x of the centre line at z."""
        if np.ndim(z) == 0:                            # the layout's many single points: plain floats
            i = min(max(bisect.bisect_right(self.cl_z, float(z)) - 1, 0), len(self.cl_abc) - 1)
            a, b, c = self.cl_abc[i]
            u = float(z) - float(self.cl_z[i])
            return float(a + b * u + c * u * u)
        if not self.cl_abc[:, 2].any() and np.all(self.cl_abc[:, 1] == self.cl_abc[0, 1]):
            a, b = self.cl_abc[0, :2]                  # a straight road: one line, no look-up
            return a + b * (np.asarray(z, np.float64) - self.cl_z[0])
        i, u = self._piece(np.asarray(z, np.float64))
        abc = self.cl_abc
        return abc[i, 0] + abc[i, 1] * u + abc[i, 2] * u * u

    def slope_x(self, z: np.ndarray) -> np.ndarray:
        """dx_c/dz: the tangent of the road's heading at z."""
        if np.ndim(z) == 0:
            i = min(max(bisect.bisect_right(self.cl_z, float(z)) - 1, 0), len(self.cl_abc) - 1)
            return float(self.cl_abc[i, 1] + 2.0 * self.cl_abc[i, 2] * (float(z) - float(self.cl_z[i])))
        i, u = self._piece(np.asarray(z, np.float64))
        return self.cl_abc[i, 1] + 2.0 * self.cl_abc[i, 2] * u

    def ground_y(self, z: np.ndarray) -> np.ndarray:
        """y of the ground at z (y down: smaller is higher)."""
        return np.interp(z, self.gr_z, self.gr_y)

    def offset(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Road coordinate ℓ = x − x_c(z)."""
        return x - self.centre_x(z)

    def boxes_at(self, time: float) -> OBoxes:
        """The static boxes and the traffic at ``time`` seconds (vehicles after the static ones)."""
        if not self.traffic:
            return self.boxes
        n = len(self.traffic)
        centre, half, yaw = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
        for k, v in enumerate(self.traffic):
            half[k] = (v.width / 2, v.height / 2, v.length / 2)
            if v.cross:
                x, z = v.offset + v.speed * time, v.z0
                yaw[k] = np.pi / 2 if v.speed >= 0 else -np.pi / 2
            else:                                  # the speed is along the road, not along z
                z = v.z0 + v.speed * time / np.sqrt(1.0 + float(self.slope_x(v.z0)) ** 2)
                x = float(self.centre_x(z)) + v.offset
                yaw[k] = np.arctan(float(self.slope_x(z))) + (np.pi if v.speed < 0 else 0.0)
            centre[k] = (x, float(self.ground_y(z)) - 0.12 - v.height / 2, z)
        lit = self.lights_always
        cars = OBoxes(centre, half, yaw, np.full(n, CAR, np.int8),
                      np.array([v.colour for v in self.traffic], np.float32), np.full(n, -1),
                      np.array([v.tail or lit for v in self.traffic]), np.array([v.head or lit for v in self.traffic]),
                      np.array([v.speed != 0 for v in self.traffic]))
        return OBoxes.concat([self.boxes, cars])


# ------------------------------------------------------------------------------ ray casting
def _ground(best: _Best, w: World, o: np.ndarray, d: np.ndarray, z_lo: float, z_hi: float) -> None:
    zk, yk = w.gr_z, w.gr_y
    # pieces: flat before the first knot, linear between knots, flat after the last
    bounds = np.r_[-np.inf, zk, np.inf]
    ys = np.r_[yk[0], yk, yk[-1]]
    for j in range(len(bounds) - 1):
        za, zb = bounds[j], bounds[j + 1]
        if zb < z_lo or za > z_hi:
            continue
        if np.isfinite(za) and np.isfinite(zb):
            s = (ys[j + 1] - ys[j]) / (zb - za)
            y0 = ys[j] + s * (o[2] - za)                 # the piece's plane height at the ray origin's z
        else:
            s, y0 = 0.0, ys[j] if np.isinf(za) else ys[j + 1]
        denom = d[:, 1] - s * d[:, 2]
        sel = np.flatnonzero(denom > 1e-9)
        t = (y0 - o[1]) / denom[sel]
        z = o[2] + t * d[sel, 2]
        ok = (t > 0) & (z >= za) & (z < zb)
        nrm = np.array([0.0, -1.0, s]) / np.sqrt(1.0 + s * s)
        best.offer(sel[ok], t[ok], GROUND, nrm)


def _laterals(best: _Best, w: World, o: np.ndarray, d: np.ndarray, z_lo: float, z_hi: float) -> None:
    if not w.laterals:
        return
    n_pieces = len(w.cl_abc)
    # how far along z each ray's nearest hit so far lies (ground, boxes, planes)
    fwd = np.flatnonzero(d[:, 2] > 1e-6)
    reach_all = o[2] + np.where(np.isfinite(best.t[fwd]), best.t[fwd], 1e9) * d[fwd, 2]
    slope_all = d[:, 0] / np.where(d[:, 2] > 1e-6, d[:, 2], 1.0)
    slope_y_all = d[:, 1] / np.where(d[:, 2] > 1e-6, d[:, 2], 1.0)
    for i in range(n_pieces):
        za, zb = w.cl_z[i], w.cl_z[i + 1]
        if i == 0:
            za = -np.inf
        if i == n_pieces - 1:
            zb = np.inf
        if zb < z_lo or za > z_hi:
            continue
        surfaces = [s for s in w.laterals if s.z1 > max(za, z_lo) and s.z0 < min(zb, z_hi)]
        if not surfaces:
            continue
        z_start = max(za, min(s.z0 for s in surfaces), o[2])
        rays = fwd[reach_all > z_start]
        # ... and whose nearest hit now (a nearer piece's surfaces included) still does
        t_now = best.t[rays]
        reach = o[2] + np.where(np.isfinite(t_now), t_now, 1e9) * d[rays, 2]
        keep = reach > z_start
        rays, reach = rays[keep], reach[keep]
        if rays.size == 0:
            continue
        a, b, c = w.cl_abc[i]
        # the range of ℓ each ray sweeps over its part of the piece (ends, and the turning point
        # of ℓ(z) on a curved piece): a surface at X can only be met where X is in that range
        z_end = np.minimum(np.minimum(reach, zb), z_hi)
        # rays above every surface's top over the whole piece (the sky, mostly) cannot meet one
        z_far_end = min(zb, z_hi)
        inner = w.gr_z[(w.gr_z > z_start) & (w.gr_z < z_far_end)]
        g_min = float(np.min(w.ground_y(np.r_[z_start, z_far_end, inner])))
        top_max = max(s.top + abs(s.top_noise) for s in surfaces)
        y_start = o[1] + (z_start - o[2]) * slope_y_all[rays]
        y_end = o[1] + (z_end - o[2]) * slope_y_all[rays]
        low = np.maximum(y_start, y_end) >= g_min - top_max - 1e-6
        rays, z_end = rays[low], z_end[low]
        if rays.size == 0:
            continue
        slope = slope_all[rays]

        def ell(z):
            u = z - w.cl_z[i]
            return o[0] + (z - o[2]) * slope - (a + b * u + c * u * u)
        l1, l2 = ell(np.full(rays.size, z_start)), ell(z_end)
        lo_l, hi_l = np.minimum(l1, l2), np.maximum(l1, l2)
        if c != 0:
            z_turn = w.cl_z[i] + (slope - b) / (2.0 * c)
            turn = (z_turn > z_start) & (z_turn < z_end)
            lt = ell(np.where(turn, z_turn, z_start))
            lo_l, hi_l = np.where(turn, np.minimum(lo_l, lt), lo_l), np.where(turn, np.maximum(hi_l, lt), hi_l)
        u0 = o[2] - w.cl_z[i]
        C0 = o[0] - a - b * u0 - c * u0 * u0
        for s in surfaces:
            cand = np.flatnonzero((lo_l <= s.offset + 1e-6) & (hi_l >= s.offset - 1e-6))
            if cand.size == 0:
                continue
            self_rays = rays[cand]
            dx, dz = d[self_rays, 0], d[self_rays, 2]
            # x(t) − x_c(z(t)) − X = A t² + B t + (C0 − X) with z(t) = o_z + t d_z
            A = -c * dz * dz
            B = dx - b * dz - 2.0 * c * u0 * dz
            C = C0 - s.offset
            disc = B * B - 4.0 * A * C
            real = disc >= 0
            sq = np.sqrt(np.where(real, disc, 0.0))
            q = -0.5 * (B + np.where(B >= 0, sq, -sq))          # the stable pair of roots
            with np.errstate(divide="ignore", invalid="ignore"):
                roots = (q / A, C / q) if c != 0 else (C / q,)
            lo, hi = max(za, s.z0), min(zb, s.z1, z_hi)
            for t in roots:
                k = np.flatnonzero(real & np.isfinite(t) & (t > 1e-6) & (t < best.t[self_rays]))
                if k.size == 0:
                    continue
                tt = t[k]
                sel = self_rays[k]
                z = o[2] + tt * d[sel, 2]
                y = o[1] + tt * d[sel, 1]
                inz = (z >= lo) & (z < hi) & s.covers(z)
                sel, tt, z, y = sel[inz], tt[inz], z[inz], y[inz]
                g = w.ground_y(z)
                band = (y <= g - s.bottom) & (y >= g - s.top - abs(s.top_noise))
                sel, tt, z, y, g = sel[band], tt[band], z[band], y[band], g[band]
                if s.top_noise:
                    keep = y >= g - s.top_at(z)
                    sel, tt, z = sel[keep], tt[keep], z[keep]
                if sel.size == 0:
                    continue
                slope_c = b + 2.0 * c * (z - w.cl_z[i])
                nrm = np.stack([np.ones_like(slope_c), np.zeros_like(slope_c), -slope_c], 1)
                nrm /= np.sqrt(1 + slope_c ** 2)[:, None]
                facing = np.sign(-(nrm * d[sel]).sum(1))[:, None]   # towards the viewer
                best.offer(sel, tt, s.mat, (nrm * facing).astype(np.float32), -1, z)


def _planes(best: _Best, w: World, o: np.ndarray, d: np.ndarray) -> None:
    fwd = np.flatnonzero(d[:, 2] > 1e-9)
    for p in w.portals:
        if p.z < o[2]:
            continue
        t = (p.z - o[2]) / d[fwd, 2]
        x, y = o[0] + t * d[fwd, 0], o[1] + t * d[fwd, 1]
        ell, g = x - float(w.centre_x(p.z)), float(w.ground_y(p.z))
        hole = (np.abs(ell) < p.half) & (y > g - p.height)
        ok = (np.abs(ell) < p.extent) & (y >= g - p.top) & (y <= g) & ~hole
        best.offer(fwd[ok], t[ok], PORTAL, np.array([0.0, 0.0, -1.0]), -1, x[ok])
    for c in w.ceilings:
        up = np.flatnonzero(d[:, 1] < -1e-9)
        yc = float(w.ground_y(c.z0)) - c.height
        t = (yc - o[1]) / d[up, 1]
        x, z = o[0] + t * d[up, 0], o[2] + t * d[up, 2]
        ok = (t > 0) & (z >= c.z0) & (z < c.z1) & (np.abs(w.offset(x, z)) < c.half)
        best.offer(up[ok], t[ok], CEILING, np.array([0.0, 1.0, 0.0]), -1, z[ok])
    zb, top, amp = w.backdrop
    if zb > o[2]:
        t = (zb - o[2]) / d[fwd, 2]
        open_ = t < best.t[fwd]                       # rays not stopped before the backdrop
        fwd, t = fwd[open_], t[open_]
        x, y = o[0] + t * d[fwd, 0], o[1] + t * d[fwd, 1]
        hill = top + amp * (2.0 * value_noise(x, np.full(x.shape, zb), 60.0) - 1.0) \
            + 0.3 * amp * (2.0 * value_noise(x, np.full(x.shape, zb + 7.0), 9.0) - 1.0)
        ok = y >= float(w.ground_y(zb)) - hill
        best.offer(fwd[ok], t[ok], HILLS, np.array([0.0, 0.0, -1.0]), -1, x[ok])


_BITS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64) * 2 - 1


def box_corners(b: OBoxes) -> np.ndarray:
    """World corners (N, 8, 3) of turned boxes."""
    local = _BITS[None] * b.half[:, None]                          # (N, 8, 3)
    cy, sy = np.cos(b.yaw)[:, None], np.sin(b.yaw)[:, None]
    x = cy * local[..., 0] + sy * local[..., 2]
    z = -sy * local[..., 0] + cy * local[..., 2]
    return b.centre[:, None] + np.stack([x, local[..., 1], z], -1)


def _boxes(best: _Best, b: OBoxes, o, d, c2w, K, height, width) -> None:
    """Slab test of every (pixel, box) pair inside the boxes' screen rectangles, in each box's
    own frame (rays turned by −yaw)."""
    if len(b) == 0:
        return
    corners = box_corners(b)
    rects = screen_rects(corners, c2w, K, height, width)
    w2c = np.linalg.inv(c2w)
    near = (corners @ w2c[2, :3] + w2c[2, 3]).min(1)
    # near boxes first: what they hide, the far ones need not be tested against
    first = near < BOX_SPLIT
    for part in (np.flatnonzero(first), np.flatnonzero(~first)):
        if part.size:
            _box_pairs(best, b, part, rects, near, o, d, width)


BOX_SPLIT = 25.0     # m: boxes nearer than this are cast before the others


def _box_pairs(best: _Best, b: OBoxes, part: np.ndarray, rects: np.ndarray, near: np.ndarray, o, d,
               width: int) -> None:
    """The slab tests of boxes ``part`` (indices into b) against their rectangles' pixels."""
    local, pix = rect_pixels(rects[part], width)
    if local.size == 0:
        return
    box = part[local]
    # t is the camera z-depth: a pixel whose nearest hit so far is nearer than a box's nearest
    # corner cannot see that box
    ahead = best.t[pix] > near[box]
    pix, box = pix[ahead], box[ahead]
    if pix.size == 0:
        return
    cy, sy = np.cos(b.yaw), np.sin(b.yaw)
    rel = o - b.centre                                          # (N, 3) origin relative to each box
    ol = np.stack([cy * rel[:, 0] - sy * rel[:, 2], rel[:, 1], sy * rel[:, 0] + cy * rel[:, 2]], 1).astype(np.float32)
    d32 = d.astype(np.float32)
    dx, dy, dz = d32[pix, 0], d32[pix, 1], d32[pix, 2]
    cyb, syb = cy.astype(np.float32)[box], sy.astype(np.float32)[box]
    dl = (cyb * dx - syb * dz, dy, syb * dx + cyb * dz)
    half = b.half.astype(np.float32)
    tnear, tfar, entry = slab_distances(list(dl), [-half[box, ax] - ol[box, ax] for ax in range(3)],
                                        [half[box, ax] - ol[box, ax] for ax in range(3)])
    ok = (tnear <= tfar) & (tnear > 0)
    pix, box, tnear, entry = pix[ok], box[ok], tnear[ok].astype(np.float64), entry[ok]
    if pix.size == 0:
        return
    sign = -np.sign(np.choose(entry, [dl[0][ok], dl[1][ok], dl[2][ok]]))
    order = np.lexsort((tnear, pix))             # by pixel, nearest box first
    first = np.r_[True, pix[order][1:] != pix[order][:-1]]
    order = order[first]
    pix, box, tnear, entry, sign = pix[order], box[order], tnear[order], entry[order], sign[order]
    nl = np.zeros((len(pix), 3))
    nl[np.arange(len(pix)), entry] = sign         # the entry face's normal in the box frame
    cb, sb = cy[box], sy[box]
    normal = np.stack([cb * nl[:, 0] + sb * nl[:, 2], nl[:, 1], -sb * nl[:, 0] + cb * nl[:, 2]], 1)
    kinds = b.kind[box]
    for kind in np.unique(kinds):
        m = kinds == kind
        best.offer(pix[m], tnear[m], kind, normal[m].astype(np.float32), box[m])


def cast_world(w: World, boxes: OBoxes, c2w: np.ndarray, K: np.ndarray, height: int, width: int) -> Hits:
    """First hit of every pixel's ray in world ``w`` with ``boxes`` (static and traffic at the
    frame's time) for camera pose c2w. Ground hits are classified by their road coordinate;
    ``Hits.u`` is the texture coordinate along a surface (z on laterals, the face's horizontal
    coordinate on boxes)."""
    d = camera_rays(K, height, width) @ c2w[:3, :3].T
    o = c2w[:3, 3].astype(np.float64)
    best = _Best(height * width)
    z_lo, z_hi = o[2] - 1.0, o[2] + FAR
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        _ground(best, w, o, d, z_lo, z_hi)
        _boxes(best, boxes, o, d, c2w, K, height, width)
        _planes(best, w, o, d)
        _laterals(best, w, o, d, z_lo, z_hi)
    best.t[best.t <= 0] = np.inf
    best.mat[~np.isfinite(best.t)] = SKY
    g = np.flatnonzero(best.mat == GROUND)
    if g.size:
        p = o + best.t[g, None] * d[g]
        best.mat[g] = classify_ground(w, p[:, 0], p[:, 2])
    return Hits(best.t, best.mat, best.normal, best.idx, best.u, o, d, height, width)


def classify_ground(w: World, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Material of ground points from their road coordinate (and the cross road)."""
    ell = np.abs(w.offset(x, z))
    mat = np.full(x.shape, GRASS, np.int8)
    if w.fields:
        mat[ell > w.road_half + w.shoulder + w.verge] = FIELD
    mat[ell <= w.road_half + w.shoulder] = GRAVEL if w.sidewalk == 0 else SIDEWALK
    if w.sidewalk:
        mat[ell <= w.road_half + w.sidewalk] = SIDEWALK
    road = ell <= w.road_half
    if w.cross is not None:
        zc, half = w.cross
        across = np.abs(z - zc) <= half
        road |= across
        mat[~road & (np.abs(z - zc) <= half + w.sidewalk)] = SIDEWALK
    mat[road] = ROAD
    return mat


def moving_mask(hits: Hits, boxes: OBoxes) -> np.ndarray:
    """(H, W) bool: pixels whose first hit is a moving box (the traffic)."""
    out = np.zeros(hits.t.size, bool)
    sel = np.flatnonzero((hits.mat == CAR) & (hits.idx >= 0))     # only vehicles move
    if len(boxes) and sel.size:
        out[sel] = boxes.moving[hits.idx[sel]]
    return out.reshape(hits.height, hits.width)
