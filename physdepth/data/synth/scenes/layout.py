"""Building blocks shared by the open scene types: centre line, ground, camera path, roadside
objects (trees, posts, lamps, houses) and traffic. Each draws from the generator it is given,
in a fixed order, so a scene is a pure function of its seed."""
from __future__ import annotations

import numpy as np

from physdepth.data.synth.camera import Camera
from physdepth.data.synth.scene import CAR, FRAME_DT, POLE, _CAR_COLOURS, _WALL_COLOURS, _rot_yaw_pitch
from physdepth.data.synth.scenes.world import BUILDING, POST, TREE, TRUNK, OBoxes, Vehicle, World

MAX_SLOPE = 0.45          # the steepest heading of the road against z (24°)


def centre_line(rng: np.random.Generator, z_lo: float, z_hi: float, p_curve: float,
                kappa: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Pieces of 40–110 m, each straight or (with probability ``p_curve``) of a curvature drawn
    from ``kappa`` (1/m) to either side; the heading stays within ±MAX_SLOPE. Returns knots
    (n+1,) and coefficients (n, 3) of x_c = a + b u + c u², x_c(z_lo) = 0; beyond the last knot
    the road runs straight."""
    knots, abc = [z_lo], []
    a, b = 0.0, rng.uniform(-0.04, 0.04)
    z = z_lo
    while z < z_hi:
        length = rng.uniform(40.0, 110.0)
        k = rng.uniform(*kappa) * rng.choice([-1.0, 1.0]) if rng.random() < p_curve else 0.0
        if abs(b + k * length) > MAX_SLOPE:
            k = -k
        c = 0.5 * k
        abc.append((a, b, c))
        a, b = a + b * length + c * length * length, b + 2 * c * length
        z += length
        knots.append(z)
    abc.append((a, b, 0.0))
    knots.append(z + 1e5)
    return np.array(knots), np.array(abc)


def ground(rng: np.random.Generator, z_lo: float, z_hi: float, y0: float, grade: float,
           flat: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear ground through (z_lo, y0): pieces of 50–110 m with grades up to
    ±``grade`` (y down, so a rising road has falling y); flat on ``flat`` (z0, z1)."""
    zs, ys = [z_lo - 60.0], [y0]
    z, y = z_lo - 60.0, y0
    while z < z_hi:
        length = rng.uniform(50.0, 110.0)
        g = rng.uniform(-grade, grade) if grade > 0 else 0.0
        if flat is not None and z + length > flat[0] - 20 and z < flat[1] + 20:
            g = 0.0
        z, y = z + length, y - g * length
        zs.append(z)
        ys.append(y)
    zs, ys = np.array(zs), np.array(ys)
    ys += y0 - np.interp(z_lo, zs, ys)              # the ground passes through (z_lo, y0)
    return zs, ys


def trajectory(rng: np.random.Generator, w: World, cam: Camera, n_frames: int, z0: float,
               speed0: float, accel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera following the road at 10 Hz: speed as the canyon's (5–15 m/s, gentle
    acceleration), heading along the road with a slow sway, height and pitch from the ground
    under the car's axles (1.4 m ahead and behind). Returns camera-to-world poses (n, 4, 4),
    distances (n,) (distance[0]: the step before frame 0) and the pose one frame before frame 0."""
    idx = np.arange(-1, n_frames)
    speed = np.clip(speed0 + accel * idx * FRAME_DT, 4.0, 16.0)
    sway_amp, sway_w, sway_ph = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.2), rng.uniform(0, 2 * np.pi)
    yaw_noise = np.radians(0.1) * rng.standard_normal(idx.size)
    pitch = np.radians(rng.uniform(-1.0, 1.0)) + np.radians(0.25) * rng.standard_normal(idx.size)
    lift = 0.01 * rng.standard_normal(idx.size)
    z = np.empty(idx.size)
    z[0] = z0
    for k in range(1, idx.size):                    # metres along the road → metres along z
        z[k] = z[k - 1] + speed[k] * FRAME_DT / np.sqrt(1.0 + float(w.slope_x(z[k - 1])) ** 2)
    sway = sway_amp * np.sin(sway_w * idx + sway_ph)
    x = w.centre_x(z) + w.ego_offset + sway
    back, front = w.ground_y(z - 1.4), w.ground_y(z + 1.4)
    y = 0.5 * (back + front) - cam.height + lift
    heading = np.arctan(w.slope_x(z)) + np.gradient(sway) / np.maximum(speed * FRAME_DT, 1e-3) + yaw_noise
    pitch = pitch + np.arctan((back - front) / 2.8)        # nose up on a rising road
    poses = np.tile(np.eye(4), (idx.size, 1, 1))
    for k in range(idx.size):
        poses[k, :3, :3] = _rot_yaw_pitch(heading[k], pitch[k])
        poses[k, :3, 3] = (x[k], y[k], z[k])
    dist = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return poses[1:], dist, poses[0]


class Facades:
    """Per-building tables (colour, height, window period, lit share), as the canyon keeps."""

    def __init__(self) -> None:
        self.colour: list = []
        self.height: list = []
        self.period: list = []
        self.lit: list = []

    def add(self, rng: np.random.Generator, height: float) -> int:
        self.colour.append(_WALL_COLOURS[rng.integers(len(_WALL_COLOURS))] * rng.uniform(0.8, 1.15, 3))
        self.height.append(height)
        self.period.append(rng.uniform(2.2, 3.8))
        self.lit.append(rng.uniform(0.1, 0.6))
        return len(self.height) - 1

    def arrays(self) -> dict:
        return dict(colour=np.array(self.colour, np.float32).reshape(-1, 3), height=np.array(self.height),
                    win_period=np.array(self.period), lit_frac=np.array(self.lit))


class BoxList:
    """Collects static boxes, then freezes them into OBoxes."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, centre, half, yaw: float, kind: int, colour, tex: int = -1, tail: bool = False,
            head: bool = False) -> None:
        self.rows.append((np.asarray(centre, float), np.asarray(half, float), float(yaw), kind,
                          np.asarray(colour, np.float32), tex, tail, head))

    def boxes(self) -> OBoxes:
        if not self.rows:
            return OBoxes.empty()
        c, h, y, k, col, t, tl, hd = zip(*self.rows)
        return OBoxes(np.array(c), np.array(h), np.array(y), np.array(k, np.int8), np.array(col, np.float32),
                      np.array(t, np.int64), np.array(tl, bool), np.array(hd, bool), np.zeros(len(c), bool))


def on_road(w: World, z: float, offset: float, up: float) -> np.ndarray:
    """World point at road coordinates (z, ℓ = offset), ``up`` metres above the ground."""
    return np.array([float(w.centre_x(z)) + offset, float(w.ground_y(z)) - up, z])


def heading(w: World, z: float) -> float:
    return float(np.arctan(w.slope_x(z)))


def trees(rng, w: World, out: BoxList, z_lo: float, z_hi: float, offsets: tuple[float, float],
          spacing: tuple[float, float], sides=(-1.0, 1.0), p: float = 1.0) -> None:
    """Trees along the road: a trunk and two turned crown boxes each."""
    for side in sides:
        z = z_lo + rng.uniform(0, spacing[1])
        while z < z_hi:
            if rng.random() < p:
                ell = side * rng.uniform(*offsets)
                trunk_h, r, crown_h = rng.uniform(1.5, 3.5), rng.uniform(1.2, 3.2), rng.uniform(2.0, 5.0)
                green = np.array([0.07, 0.16, 0.05]) * rng.uniform(0.7, 1.4, 3)
                base = on_road(w, z, ell, 0.0)
                out.add(base - [0, trunk_h / 2 + 0.3, 0], (0.15, trunk_h / 2 + 0.3, 0.15), 0.0, TRUNK, (0.2, 0.14, 0.09))
                out.add(base - [0, trunk_h + crown_h / 2, 0], (r, crown_h / 2, r), rng.uniform(0, np.pi / 2), TREE, green)
                out.add(base - [0, trunk_h + crown_h * 0.9, 0], (0.65 * r, crown_h * 0.35, 0.65 * r),
                        rng.uniform(0, np.pi / 2), TREE, green * 1.1)
            z += rng.uniform(*spacing)


def strip(w: World, out: BoxList, spans: list[tuple[float, float]], offset: float, bottom: float, top: float,
          kind: int, colour, thick: float, seg: float, rng: np.random.Generator | None = None,
          jitter: float = 0.0) -> None:
    """A low strip along the road at ``offset`` (a guard rail, a hedge) as boxes ``seg`` m long
    following the bends and slopes, ``bottom`` … ``top`` m above the ground (the top ± ``jitter``
    per box). Boxes, not a road-side surface: low things are cheaper to cast that way."""
    for a, b in spans:
        zc = np.arange(a + seg / 2, b, seg)
        if zc.size == 0:
            continue
        tops = top + (rng.uniform(-jitter, jitter, zc.size) if rng is not None and jitter else 0.0)
        x, g, yaw = w.centre_x(zc) + offset, w.ground_y(zc), np.arctan(w.slope_x(zc))
        for k in range(zc.size):
            h = tops[k] - bottom if np.ndim(tops) else top - bottom
            out.add((x[k], g[k] - bottom - h / 2, zc[k]), (thick / 2, h / 2, seg / 2 + 0.02), yaw[k], kind, colour)


def posts(w: World, out: BoxList, z_lo: float, z_hi: float, offset: float, spacing: float = 50.0) -> None:
    """Delineator posts (white, an orange reflector near the top) on both road edges."""
    z = z_lo - (z_lo % spacing)
    while z < z_hi:
        for side in (-1.0, 1.0):
            out.add(on_road(w, z, side * offset, 0.5), (0.06, 0.5, 0.06), heading(w, z), POST, (0.75, 0.75, 0.72))
        z += spacing


def lamp_row(rng, w: World, out: BoxList, z_lo: float, z_hi: float, offset: float,
             spacing: tuple[float, float], alternate: bool, height: float = 7.5) -> np.ndarray:
    """Street lamps on poles at ±offset with arms over the road; returns the lamp heads (L, 3)."""
    lamps = []
    z, side = z_lo + rng.uniform(0, 10), rng.choice([-1.0, 1.0])
    step = rng.uniform(*spacing)
    while z < z_hi:
        sides = (side,) if alternate else (-1.0, 1.0)
        for s in sides:
            yaw = heading(w, z)
            out.add(on_road(w, z, s * offset, height / 2 + 0.1), (0.09, height / 2 + 0.1, 0.09), yaw, POLE, (0.18,) * 3)
            arm = 1.6
            out.add(on_road(w, z, s * (offset - arm / 2), height + 0.12), (arm / 2, 0.07, 0.06), yaw, POLE, (0.18,) * 3)
            lamps.append(on_road(w, z, s * (offset - arm + 0.2), height))
        z += step
        side = -side
    return np.array(lamps).reshape(-1, 3)


def houses(rng, w: World, out: BoxList, fac: Facades, z_lo: float, z_hi: float, n: int,
           offsets: tuple[float, float]) -> None:
    """A few low buildings (farm houses, barns) set back from the road."""
    for _ in range(n):
        z = rng.uniform(z_lo, z_hi)
        ell = rng.choice([-1.0, 1.0]) * rng.uniform(*offsets)
        h, wd, ln = rng.uniform(4.0, 9.0), rng.uniform(6.0, 12.0), rng.uniform(8.0, 20.0)
        bid = fac.add(rng, h)
        out.add(on_road(w, z, ell, h / 2), (wd / 2, h / 2, ln / 2), heading(w, z) + rng.uniform(-0.2, 0.2),
                BUILDING, fac.colour[bid], bid)


def vehicle(rng, offset: float, z0: float, speed: float) -> Vehicle:
    """A car (or, one time in six, a van / truck) with random paint."""
    if rng.random() < 1 / 6:
        length, width, height = rng.uniform(5.5, 9.0), rng.uniform(2.1, 2.45), rng.uniform(2.3, 3.2)
    else:
        length, width, height = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
    colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
    return Vehicle(offset, z0, speed, length, width, height, colour)


def traffic(rng, lanes_same: list[float], lanes_oncoming: list[float], z0: float, speed0: float,
            ego_offset: float, n_leading: int, n_oncoming: int) -> list[Vehicle]:
    """Leading vehicles in our direction (a little slower or faster than us, 15–80 m ahead) and
    oncoming ones (8–20 m/s towards us, 15–180 m ahead), at least 12 m apart in a lane."""
    out: list[Vehicle] = []
    taken: dict[float, list[float]] = {}

    def free(lane: float, z: float) -> bool:
        return all(abs(z - q) > 12.0 for q in taken.get(lane, [])) and not (lane == ego_offset and z < z0 + 15)

    for lanes, count, speeds, ahead in ((lanes_same, n_leading, (-2.5, 2.0), (15.0, 80.0)),
                                        (lanes_oncoming, n_oncoming, None, (15.0, 180.0))):
        for _ in range(count):
            if not lanes:
                break
            lane = lanes[int(rng.integers(len(lanes)))]
            z = z0 + rng.uniform(*ahead)
            v = max(3.0, speed0 + rng.uniform(*speeds)) if speeds else -rng.uniform(8.0, 20.0)
            car = vehicle(rng, lane, z, v)
            if free(lane, z):
                taken.setdefault(lane, []).append(z)
                out.append(car)
    return out


def parked(rng, w: World, out: BoxList, z_lo: float, z_hi: float, offset: float, p: float) -> None:
    """Static parked cars along one road edge (``offset`` signed), in slots of 5.6–7.5 m."""
    z = z_lo + rng.uniform(0, 6)
    while z < z_hi:
        slot = rng.uniform(5.6, 7.5)
        if rng.random() < p:
            length, width, h = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.8)
            yaw = heading(w, z) + (np.pi if offset < 0 else 0.0)
            out.add(on_road(w, z, offset, 0.12 + h / 2), (width / 2, h / 2, length / 2), yaw, CAR,
                    _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))])
        z += slot
