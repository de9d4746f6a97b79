"""Geometry of the synthetic street world: procedural layout, camera path and vectorised ray casting.

World frame = camera frame at rest: x right, y down, z forward along the street (KITTI /
Monodepth2 convention). The camera rides at y = 0, the road surface is the plane y = GROUND_Y.
Everything is an axis-aligned primitive whose intersections are evaluated for all pixels at once:
road / sidewalk planes, curb faces, facade planes (one per street side, split into buildings and
gaps along z and looked up with searchsorted), the end-of-street wall, and boxes (parked cars,
poles, lamp arms) tested only inside their projected screen rectangle.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GROUND_Y = 1.5          # camera height above the road (m); y points down
CURB_H = 0.15           # sidewalk height above the road (m)
ROAD_HALF = 6.0         # road half width: kerb at |x| = 6 m
PARK_X = 4.95           # centre of the parking lanes (|x|)
LANE_X = 1.9            # our lane centre (right-hand traffic)
LAMP_X = 5.3            # lamp heads hang over the road edge (|x|)
POLE_X = 6.6
LAMP_H = 6.9            # lamp head height above the road (m)
FRAME_DT = 0.1          # 10 Hz

# material ids
SKY, ROAD, SIDEWALK, CURB, FACADE, CAR, POLE = range(7)

_CAR_COLOURS = np.array([[0.55, 0.05, 0.04], [0.05, 0.12, 0.35], [0.6, 0.6, 0.62], [0.08, 0.08, 0.09],
                         [0.75, 0.74, 0.7], [0.15, 0.3, 0.18], [0.35, 0.33, 0.3], [0.6, 0.45, 0.1]],
                        dtype=np.float32)
_WALL_COLOURS = np.array([[0.45, 0.22, 0.15], [0.62, 0.55, 0.45], [0.42, 0.42, 0.42], [0.7, 0.66, 0.58],
                          [0.35, 0.3, 0.27], [0.55, 0.38, 0.25], [0.5, 0.52, 0.55]], dtype=np.float32)


@dataclass
class Boxes:
    """Axis-aligned boxes: lo/hi corners (N, 3), kind (CAR or POLE), colour (N, 3), lights on."""
    lo: np.ndarray
    hi: np.ndarray
    kind: np.ndarray
    colour: np.ndarray
    lights: np.ndarray


@dataclass
class Street:
    """One procedural street. Facade tables are indexed by a global building id.

    Side s ∈ {0: left (x < 0), 1: right}: `edges[s]` are the z boundaries of its segments,
    `seg_id[s]` the building id of each segment, `gap[s]` whether a segment is a gap (then its id
    describes the back wall seen through it). `xb[s]` is the facade setback |x|, `xback[s]` the
    back wall |x| in gaps. `height`, `colour`, `win_period`, `lit_frac` are per building id.
    """
    edges: list[np.ndarray]
    seg_id: list[np.ndarray]
    gap: list[np.ndarray]
    xb: np.ndarray
    xback: np.ndarray
    height: np.ndarray
    colour: np.ndarray
    win_period: np.ndarray
    lit_frac: np.ndarray
    z_end: float
    end_id: int
    boxes: Boxes
    lamps: np.ndarray          # (L, 3) lamp head positions
    sun_dir: np.ndarray        # unit vector towards the sun (y < 0 = above the horizon)
    tex_offset: np.ndarray     # (2,) world-texture offset, so streets do not share a pattern


def intrinsics(height: int, width: int) -> np.ndarray:
    """KITTI-like pinhole K (square pixels, horizontal FOV ≈ 81°, principal point at the centre).

    Pixel-corner convention: pixel (i, j) covers [j, j+1) × [i, i+1), its centre is (j+0.5, i+0.5).
    """
    f = 0.58 * width
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1]], dtype=np.float64)


def _rot_yaw_pitch(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])   # positive pitch looks up
    return r_yaw @ r_pitch


def make_trajectory(rng: np.random.Generator, n_frames: int, z0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera path at 10 Hz: speed 5–15 m/s with gentle acceleration, slow yaw sway, pitch jitter.

    Returns camera-to-world poses (n, 4, 4) and distances (n,) where distance[i] is the metres
    travelled from frame i−1 to i (distance[0] = the step before frame 0, as if it existed).
    """
    speed0 = rng.uniform(5.0, 15.0)
    accel = rng.uniform(-0.5, 0.5)
    yaw_amp, yaw_w, yaw_ph = np.radians(rng.uniform(0.3, 1.5)), rng.uniform(0.05, 0.2), rng.uniform(0, 2 * np.pi)
    pitch0 = np.radians(rng.uniform(-1.0, 1.0))
    idx = np.arange(-1, n_frames)
    speed = np.clip(speed0 + accel * idx * FRAME_DT, 4.0, 16.0)
    yaw = yaw_amp * np.sin(yaw_w * idx + yaw_ph) + np.radians(0.1) * rng.standard_normal(idx.size)
    pitch = pitch0 + np.radians(0.25) * rng.standard_normal(idx.size)      # suspension jitter
    heading = yaw_amp * np.sin(yaw_w * idx + yaw_ph)                         # motion follows the sway
    step = speed * FRAME_DT
    pos = np.zeros((idx.size, 3))
    pos[:, 0] = LANE_X + rng.uniform(-0.3, 0.3) + np.cumsum(step * np.sin(heading))
    pos[:, 1] = 0.01 * rng.standard_normal(idx.size)
    pos[:, 2] = z0 + np.cumsum(step * np.cos(heading))
    poses = np.tile(np.eye(4), (idx.size, 1, 1))
    for k in range(idx.size):
        poses[k, :3, :3] = _rot_yaw_pitch(yaw[k], pitch[k])
        poses[k, :3, 3] = pos[k]
    dist = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    return poses[1:], dist


def _facade_side(rng: np.random.Generator, z_lo: float, z_hi: float, first_id: int):
    """Segments of one street side: buildings (8–30 m) with occasional gaps (4–12 m)."""
    edges, ids, gaps = [z_lo], [], []
    heights, colours, periods, lit = [], [], [], []
    z, prev_gap = z_lo, True
    while z < z_hi:
        is_gap = (not prev_gap) and rng.random() < 0.25
        length = rng.uniform(4.0, 12.0) if is_gap else rng.uniform(8.0, 30.0)
        z += length
        edges.append(z)
        ids.append(first_id + len(heights))
        gaps.append(is_gap)
        heights.append(rng.uniform(4.0, 10.0) if is_gap else rng.uniform(7.0, 24.0))
        colours.append(_WALL_COLOURS[rng.integers(len(_WALL_COLOURS))] * rng.uniform(0.8, 1.15, 3))
        periods.append(rng.uniform(2.2, 3.8))
        lit.append(rng.uniform(0.1, 0.6))
        prev_gap = is_gap
    # a gap must be followed by a building (the gap's far side wall)
    edges.append(z + 30.0)
    ids.append(first_id + len(heights))
    gaps.append(False)
    heights.append(rng.uniform(7.0, 24.0))
    colours.append(_WALL_COLOURS[rng.integers(len(_WALL_COLOURS))])
    periods.append(rng.uniform(2.2, 3.8))
    lit.append(rng.uniform(0.1, 0.6))
    return (np.array(edges), np.array(ids), np.array(gaps), heights, colours, periods, lit)


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)


def make_street(rng: np.random.Generator, z_min: float, z_max: float) -> Street:
    """Lay out a street covering camera positions z_min … z_max, ending in a cross wall ahead."""
    z_end = z_max + rng.uniform(110.0, 180.0)
    edges, seg_id, gap = [], [], []
    height, colour, period, lit = [], [], [], []
    for _ in range(2):
        e, i, g, h, c, p, f = _facade_side(rng, z_min - 40.0, z_end, len(height))
        edges.append(e)
        seg_id.append(i)
        gap.append(g)
        height += h
        colour += c
        period += p
        lit += f
    end_id = len(height)
    height.append(rng.uniform(12.0, 26.0))
    colour.append(_WALL_COLOURS[rng.integers(len(_WALL_COLOURS))])
    period.append(rng.uniform(2.2, 3.8))
    lit.append(rng.uniform(0.2, 0.6))
    xb = rng.uniform(9.0, 11.5, 2)

    los, his, kinds, cols, lights = [], [], [], [], []
    for side in (-1.0, 1.0):        # parked cars in slots along both kerbs
        z = z_min - 15.0 + rng.uniform(0, 6)
        while z < z_end - 15.0:
            slot = rng.uniform(5.6, 7.5)
            if rng.random() < 0.6:
                length, width, h = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.8)
                xc = side * (PARK_X + rng.uniform(-0.15, 0.15))
                lo, hi = _box([xc - width / 2, GROUND_Y - h, z], [xc + width / 2, GROUND_Y - 0.12, z + length])
                los.append(lo); his.append(hi); kinds.append(CAR)
                cols.append(_CAR_COLOURS[rng.integers(len(_CAR_COLOURS))])
                lights.append(side > 0 and rng.random() < 0.25)   # right-side cars show us their rear
            z += slot
    for k in range(rng.integers(1, 4)):   # traffic queued at the junction ahead, brake lights on
        z = z_end - 6.5 - k * 6.5
        length, width, h = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
        xc = LANE_X + rng.uniform(-0.3, 0.3)
        lo, hi = _box([xc - width / 2, GROUND_Y - h, z], [xc + width / 2, GROUND_Y - 0.12, z + length])
        los.append(lo); his.append(hi); kinds.append(CAR)
        cols.append(_CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]); lights.append(True)
    lamps = []
    z, side = z_min - 20.0 + rng.uniform(0, 10), rng.choice([-1.0, 1.0])
    spacing = rng.uniform(20.0, 30.0)
    while z < z_end - 5.0:
        lo, hi = _box([side * POLE_X - 0.09, GROUND_Y - LAMP_H - 0.2, z - 0.09], [side * POLE_X + 0.09, GROUND_Y, z + 0.09])
        los.append(lo); his.append(hi); kinds.append(POLE); cols.append(np.full(3, 0.18, np.float32)); lights.append(False)
        a, b = sorted((side * POLE_X, side * (LAMP_X - 0.3)))   # arm over the road
        lo, hi = _box([a, GROUND_Y - LAMP_H - 0.2, z - 0.06], [b, GROUND_Y - LAMP_H - 0.05, z + 0.06])
        los.append(lo); his.append(hi); kinds.append(POLE); cols.append(np.full(3, 0.18, np.float32)); lights.append(False)
        lamps.append([side * LAMP_X, GROUND_Y - LAMP_H, z])
        z += spacing
        side = -side
    boxes = Boxes(np.array(los), np.array(his), np.array(kinds), np.array(cols, dtype=np.float32),
                  np.array(lights, dtype=bool))
    sun_side = rng.choice([-1.0, 1.0])
    elev, azim = np.radians(rng.uniform(25, 55)), np.radians(rng.uniform(20, 70))
    sun = np.array([sun_side * np.cos(elev) * np.sin(azim), -np.sin(elev), np.cos(elev) * np.cos(azim)])
    return Street(edges, seg_id, gap, xb, xb + rng.uniform(6.0, 12.0, 2), np.array(height),
                  np.array(colour, dtype=np.float32), np.array(period), np.array(lit), float(z_end),
                  end_id, boxes, np.array(lamps).reshape(-1, 3), sun, rng.uniform(0, 1000, 2))


# ------------------------------------------------------------------------------ ray casting
@dataclass
class Hits:
    """Per-pixel first hits, flattened to N = H·W. t is the ray parameter for directions with unit
    camera-z, hence exactly the z-depth; inf = sky. `idx` is a building id (FACADE) or box index
    (CAR / POLE); `u` the horizontal texture coordinate on facades."""
    t: np.ndarray
    mat: np.ndarray
    normal: np.ndarray
    idx: np.ndarray
    u: np.ndarray
    origin: np.ndarray
    dirs: np.ndarray
    height: int
    width: int

    @property
    def points(self) -> np.ndarray:
        t = np.where(np.isfinite(self.t), self.t, 0.0)
        return self.origin + t[:, None] * self.dirs


def camera_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """Ray directions in the camera frame with z = 1 through pixel centres, (H·W, 3)."""
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    d = np.empty((height, width, 3), dtype=np.float64)
    d[..., 0] = u[None, :]
    d[..., 1] = v[:, None]
    d[..., 2] = 1.0
    return d.reshape(-1, 3)


class _Best:
    """Running nearest hit while primitives are tested one after another."""

    def __init__(self, n: int):
        self.t = np.full(n, np.inf)
        self.mat = np.zeros(n, np.int8)
        self.normal = np.zeros((n, 3), np.float32)
        self.idx = np.full(n, -1, np.int32)
        self.u = np.zeros(n)

    def offer(self, sel, t, mat, normal, idx=-1, u=0.0) -> None:
        """sel: index array or mask of candidate pixels, t their hit distances."""
        closer = t < self.t[sel]
        if isinstance(sel, np.ndarray) and sel.dtype == bool:
            sel = np.flatnonzero(sel)
        sel = sel[closer]
        self.t[sel] = t[closer]
        self.mat[sel] = mat
        self.normal[sel] = normal if np.ndim(normal) == 1 else normal[closer]
        self.idx[sel] = idx if np.ndim(idx) == 0 else idx[closer]
        self.u[sel] = u if np.ndim(u) == 0 else u[closer]


def _planes_ground(best: _Best, o: np.ndarray, d: np.ndarray) -> None:
    dy = d[:, 1]
    down = np.flatnonzero(dy > 1e-9)
    for level, mat, inside in ((GROUND_Y, ROAD, True), (GROUND_Y - CURB_H, SIDEWALK, False)):
        t = (level - o[1]) / dy[down]
        x = o[0] + t * d[down, 0]
        ok = (np.abs(x) <= ROAD_HALF) if inside else (np.abs(x) > ROAD_HALF)
        best.offer(down[ok], t[ok], mat, np.array([0.0, -1.0, 0.0]))
    for side in (-1.0, 1.0):   # kerb faces look into the road
        sel = np.flatnonzero(side * d[:, 0] > 1e-9)
        t = (side * ROAD_HALF - o[0]) / d[sel, 0]
        y = o[1] + t * d[sel, 1]
        ok = (y >= GROUND_Y - CURB_H) & (y <= GROUND_Y) & (t > 0)
        best.offer(sel[ok], t[ok], CURB, np.array([-side, 0.0, 0.0]))


def _plane_x(o, d, sel, x):
    t = (x - o[0]) / d[sel, 0]
    return t, o[1] + t * d[sel, 1], o[2] + t * d[sel, 2]


def _facades(best: _Best, st: Street, o: np.ndarray, d: np.ndarray) -> None:
    for s, side in enumerate((-1.0, 1.0)):
        sel = np.flatnonzero(side * d[:, 0] > 1e-9)
        xb, xback = side * st.xb[s], side * st.xback[s]
        t, y, z = _plane_x(o, d, sel, xb)
        edges = st.edges[s]
        k = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, len(edges) - 2)
        bid = st.seg_id[s][k]
        top = GROUND_Y - st.height[bid]
        is_gap = st.gap[s][k]
        front = ~is_gap & (y >= top) & (z >= edges[0])
        best.offer(sel[front], t[front], FACADE, np.array([-side, 0.0, 0.0]), bid[front], z[front])
        # rays entering a gap: the next building's side wall, else the back wall
        g = np.flatnonzero(is_gap)
        sg, kg = sel[g], k[g]
        z1 = edges[kg + 1]
        t1 = (z1 - o[2]) / d[sg, 2]
        x1, y1 = o[0] + t1 * d[sg, 0], o[1] + t1 * d[sg, 1]
        nxt = st.seg_id[s][kg + 1]
        wall = (side * x1 <= side * xback) & (y1 >= GROUND_Y - st.height[nxt]) & (t1 > 0)
        best.offer(sg[wall], t1[wall], FACADE, np.array([0.0, 0.0, -1.0]), nxt[wall], x1[wall])
        rest = ~wall
        sb = sg[rest]
        tb, yb, zb = _plane_x(o, d, sb, xback)
        back_id = st.seg_id[s][kg[rest]]
        ok = (zb <= z1[rest]) & (yb >= GROUND_Y - st.height[back_id])
        best.offer(sb[ok], tb[ok], FACADE, np.array([-side, 0.0, 0.0]), back_id[ok], zb[ok])
    sel = np.flatnonzero(d[:, 2] > 1e-9)        # the cross wall closing the street
    t = (st.z_end - o[2]) / d[sel, 2]
    y, x = o[1] + t * d[sel, 1], o[0] + t * d[sel, 0]
    ok = y >= GROUND_Y - st.height[st.end_id]
    best.offer(sel[ok], t[ok], FACADE, np.array([0.0, 0.0, -1.0]), st.end_id, x[ok])


_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


def _screen_rects(boxes: Boxes, c2w: np.ndarray, K: np.ndarray, height: int, width: int,
                  near: float = 0.05, far: float = 250.0) -> np.ndarray:
    """Pixel rectangles (N, 4: r0, r1, c0, c1) covering each box's part in front of the camera."""
    bits = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=bool)
    corners = np.where(bits[None], boxes.hi[:, None], boxes.lo[:, None])          # (N, 8, 3)
    return screen_rects(corners, c2w, K, height, width, near, far)


def screen_rects(corners: np.ndarray, c2w: np.ndarray, K: np.ndarray, height: int, width: int,
                 near: float = 0.05, far: float = 250.0) -> np.ndarray:
    """Pixel rectangles (N, 4: r0, r1, c0, c1) covering the part in front of the camera of each
    box given by its 8 world corners (N, 8, 3), in the order of _EDGES (axis-aligned or turned)."""
    n = len(corners)
    w2c = np.linalg.inv(c2w)
    cam = corners @ w2c[:3, :3].T + w2c[:3, 3]
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]                             # (N, 12, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (near - a[..., 2]) / (b[..., 2] - a[..., 2])
    crosses = (s > 0) & (s < 1)
    clip = a + np.where(crosses, s, 0)[..., None] * (b - a)
    pts = np.concatenate([cam, clip], axis=1)
    keep = np.concatenate([cam[..., 2] >= near, crosses], axis=1)
    z = np.maximum(pts[..., 2], near)
    u = K[0, 0] * pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts[..., 1] / z + K[1, 2]
    big = 1e9
    rects = np.stack([np.where(keep, v, big).min(1), np.where(keep, v, -big).max(1),
                      np.where(keep, u, big).min(1), np.where(keep, u, -big).max(1)], axis=1)
    rects = np.stack([np.floor(rects[:, 0]), np.ceil(rects[:, 1]) + 1,
                      np.floor(rects[:, 2]), np.ceil(rects[:, 3]) + 1], axis=1)
    rects[:, :2] = np.clip(rects[:, :2], 0, height)
    rects[:, 2:] = np.clip(rects[:, 2:], 0, width)
    visible = keep.any(1) & (cam[..., 2].min(1) < far)
    rects[~visible] = 0
    return rects.astype(np.int64).reshape(n, 4)


def rect_pixels(rects: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel inside each rectangle (N, 4: r0, r1, c0, c1) of an image ``width`` wide, as
    (rectangle index, flat pixel index) pairs, rectangle by rectangle in row-major order."""
    rh, rw = rects[:, 1] - rects[:, 0], rects[:, 3] - rects[:, 2]
    area = np.where((rh > 0) & (rw > 0), rh * rw, 0)
    owner = np.repeat(np.arange(len(area)), area)
    k = np.arange(owner.size) - np.repeat(np.cumsum(area) - area, area)
    return owner, (rects[owner, 0] + k // rw[owner]) * width + rects[owner, 2] + k % rw[owner]


def slab_distances(d: list[np.ndarray], lo: list[np.ndarray], hi: list[np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slab test of rays against boxes, pair by pair: per axis the ray direction ``d[ax]`` and the
    box's faces ``lo[ax]``, ``hi[ax]`` relative to the ray's origin (float32, one entry a pair).
    Returns (t_near, t_far, the axis through which the ray enters); a hit has t_near ≤ t_far."""
    tnear = np.full(d[0].size, -np.inf, np.float32)
    tfar = np.full(d[0].size, np.inf, np.float32)
    entry = np.zeros(d[0].size, np.int8)
    for ax in range(3):
        inv = 1.0 / np.where(np.abs(d[ax]) < 1e-9, np.float32(1e-9), d[ax])
        t1, t2 = lo[ax] * inv, hi[ax] * inv
        tmin = np.minimum(t1, t2)
        entry[tmin > tnear] = ax
        tnear = np.maximum(tnear, tmin)
        tfar = np.minimum(tfar, np.maximum(t1, t2))
    return tnear, tfar, entry


def _boxes(best: _Best, boxes: Boxes, o, d, c2w, K, height, width) -> None:
    """Slab test of every (pixel, box) pair inside the boxes' screen rectangles, all at once."""
    if len(boxes.lo) == 0:
        return
    box, pix = rect_pixels(_screen_rects(boxes, c2w, K, height, width), width)
    if box.size == 0:
        return
    # per axis, structure-of-arrays: slab distances t = (corner − o) / d
    lo, hi = (boxes.lo - o).astype(np.float32), (boxes.hi - o).astype(np.float32)
    tnear, tfar, entry = slab_distances([d[pix, ax].astype(np.float32) for ax in range(3)],
                                        [lo[box, ax] for ax in range(3)], [hi[box, ax] for ax in range(3)])
    ok = (tnear <= tfar) & (tnear > 0)
    pix, box, tnear, entry = pix[ok], box[ok], tnear[ok].astype(np.float64), entry[ok]
    order = np.lexsort((tnear, pix))             # by pixel, nearest box first
    pix = pix[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    order = order[first]
    pix, box, tnear, entry = pix[first], box[order], tnear[order], entry[order]
    normal = np.zeros((len(pix), 3), np.float32)
    rows = np.arange(len(pix))
    normal[rows, entry] = -np.sign(d[pix, entry])
    kinds = boxes.kind[box]
    for kind in np.unique(kinds):
        m = kinds == kind
        best.offer(pix[m], tnear[m], kind, normal[m], box[m])


def cast_rays(street: Street, c2w: np.ndarray, K: np.ndarray, height: int, width: int) -> Hits:
    """First hit of every pixel's ray in the street for camera pose c2w (4×4 camera-to-world)."""
    d = camera_rays(K, height, width) @ c2w[:3, :3].T
    o = c2w[:3, 3].astype(np.float64)
    best = _Best(height * width)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        _planes_ground(best, o, d)
        _facades(best, street, o, d)
        _boxes(best, street.boxes, o, d, c2w, K, height, width)
    best.t[best.t <= 0] = np.inf
    best.mat[~np.isfinite(best.t)] = SKY
    return Hits(best.t, best.mat, best.normal, best.idx, best.u, o, d, height, width)
