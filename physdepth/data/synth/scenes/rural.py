"""Open roads: ``rural`` (a two-lane country road between fields, hedges, tree lines and the odd
farm, mostly unlit, so at night the headlights are the main light) and ``curve`` (a winding,
hilly road through woods with guard rails: the road's yaw and pitch, not only the camera's sway)."""
from __future__ import annotations

import numpy as np

from physdepth.data.synth.camera import Camera
from physdepth.data.synth.scenes.layout import (BoxList, Facades, centre_line, ground, houses, lamp_row,
                                                posts, strip, traffic, trees)
from physdepth.data.synth.scenes.world import HEDGE, RAIL, TREELINE, OBoxes, World, lateral

VIEW = 420.0              # m of road laid out beyond the camera's last position


def sun_direction(rng: np.random.Generator) -> np.ndarray:
    """A sun 25–55° high, to one side and ahead (the canyon's draw)."""
    side = rng.choice([-1.0, 1.0])
    elev, azim = np.radians(rng.uniform(25, 55)), np.radians(rng.uniform(20, 70))
    return np.array([side * np.cos(elev) * np.sin(azim), -np.sin(elev), np.cos(elev) * np.cos(azim)])


def segments(rng, z_lo: float, z_hi: float, p: float, length=(60.0, 200.0)) -> list[tuple[float, float]]:
    """Stretches of z where something (a hedge, a tree line, a rail) is present, gaps between."""
    out, z = [], z_lo
    while z < z_hi:
        n = rng.uniform(*length)
        if rng.random() < p:
            out.append((z, z + n))
        z += n
    return out


def empty_world(kind: str, rng, cl, gr, **kw) -> World:
    """A World with the given road and nothing along it yet (filled in by the caller)."""
    base = dict(kind=kind, cl_z=cl[0], cl_abc=cl[1], gr_z=gr[0], gr_y=gr[1], sidewalk=0.0, cross=None,
                laterals=[], portals=[], ceilings=[], boxes=OBoxes.empty(), traffic=[],
                lamps=np.zeros((0, 3)), own_lamps=[], tunnel=None, sun_dir=sun_direction(rng),
                tex_offset=rng.uniform(0, 1000, 2), colour=np.zeros((0, 3), np.float32), height=np.zeros(0),
                win_period=np.ones(0), lit_frac=np.zeros(0),
                field_colour=(np.array([0.2, 0.3, 0.1]) * rng.uniform(0.7, 1.5, 3)).astype(np.float32),
                grass_colour=(np.array([0.16, 0.26, 0.09]) * rng.uniform(0.75, 1.25, 3)).astype(np.float32))
    base.update(kw)
    return World(**base)



def _finish(w: World, rng: np.random.Generator, out: BoxList, fac: Facades, z0: float,
            speed0: float) -> World:
    """The boxes and facades placed, then the two-lane traffic (0-1 leading, 0-3 oncoming)."""
    w.boxes = out.boxes()
    for k, v in fac.arrays().items():
        setattr(w, k, v)
    w.traffic = traffic(rng, [w.ego_offset], [-w.ego_offset], z0, speed0, w.ego_offset,
                        int(rng.integers(0, 2)), int(rng.integers(0, 4)))
    return w

def rural(rng: np.random.Generator, z0: float, z_hi: float, cam: Camera, speed0: float) -> World:
    """A country road: gentle bends, nearly flat, fields beyond grass verges, hedges, tree lines,
    avenues or scattered trees, delineator posts, a lit village stretch one time in three."""
    z_lo, z_far = z0 - 60.0, z_hi + VIEW
    cl = centre_line(rng, z_lo, z_far, 0.3, (1 / 1500, 1 / 600))
    gr = ground(rng, z_lo, z_far, cam.height, 0.02)
    lane_w = rng.uniform(2.9, 3.4)
    w = empty_world("rural", rng, cl, gr, road_half=lane_w + 0.3, lane_w=lane_w, lanes=1, centre_line="dashed",
                    shoulder=rng.uniform(0.4, 1.2), verge=rng.uniform(1.5, 5.0), fields=True,
                    backdrop=(z_far, rng.uniform(12, 40), rng.uniform(6, 18)), ego_offset=lane_w / 2)
    edge = w.road_half + w.shoulder
    out, fac = BoxList(), Facades()
    for side in (-1.0, 1.0):
        strip(w, out, segments(rng, z_lo, z_far - 100, 0.5), side * (edge + w.verge + 0.4), 0.0, rng.uniform(0.9, 1.8),
              HEDGE, (0.07, 0.15, 0.05), 0.8, 3.0, rng, 0.2)
        if rng.random() < 0.75:
            w.laterals.append(lateral(side * rng.uniform(25.0, 90.0), segments(rng, z_lo, z_far + 50, 0.75, (80.0, 300.0)),
                                      0.0, rng.uniform(8, 16), TREELINE, rng.uniform(2, 5), 9.0))
    w.laterals = [s for s in w.laterals if s is not None]
    if rng.random() < 0.4:       # an avenue
        trees(rng, w, out, z_lo, z_far - 100, (edge + 1.0, edge + 3.0), (8.0, 14.0))
    else:
        trees(rng, w, out, z_lo, z_far - 100, (edge + 2.0, 40.0), (12.0, 40.0), p=0.5)
    posts(w, out, z_lo, z_far - 150, edge + 0.25)
    if rng.random() < 1 / 3:     # a village: lamps and houses close to the road
        a = z0 + rng.uniform(-60.0, 120.0)
        b = a + rng.uniform(100.0, 250.0)
        w.lamps = lamp_row(rng, w, out, a, b, edge + 0.8, (28.0, 40.0), True, 7.0)
        houses(rng, w, out, fac, a, b, int(rng.integers(3, 7)), (edge + 8.0, edge + 25.0))
    else:
        houses(rng, w, out, fac, z_lo, z_far - 100, int(rng.integers(0, 3)), (20.0, 60.0))
    return _finish(w, rng, out, fac, z0, speed0)


def curve(rng: np.random.Generator, z0: float, z_hi: float, cam: Camera, speed0: float) -> World:
    """A winding, hilly road (radii 110–350 m, grades up to 7 %) through woods and clearings, with
    guard rails, a double centre line, tall hills closing the view and rarely a lamp."""
    z_lo, z_far = z0 - 60.0, z_hi + VIEW
    cl = centre_line(rng, z_lo, z_far, 0.85, (1 / 350, 1 / 110))
    gr = ground(rng, z_lo, z_far, cam.height, 0.07)
    lane_w = rng.uniform(3.0, 3.4)
    w = empty_world("curve", rng, cl, gr, road_half=lane_w + 0.35, lane_w=lane_w, lanes=1, centre_line="double",
                    shoulder=rng.uniform(0.3, 0.8), verge=rng.uniform(1.0, 3.0), fields=rng.random() < 0.3,
                    backdrop=(z_far, rng.uniform(30, 80), rng.uniform(12, 30)), ego_offset=lane_w / 2)
    edge = w.road_half + w.shoulder
    forest = []
    out, fac = BoxList(), Facades()
    for side in (-1.0, 1.0):
        # 2 m pieces: a level box on a 7 % grade is then off the slope by 7 cm at its ends
        strip(w, out, segments(rng, z_lo, z_far - 150, 0.6), side * (edge + 0.3), 0.45, 0.8, RAIL,
              (0.5, 0.5, 0.52), 0.1, 2.0)
        off = rng.uniform(10.0, 30.0)
        forest.append(off)
        w.laterals.append(lateral(side * off, segments(rng, z_lo, z_far + 50, 0.8, (100.0, 300.0)), 0.0,
                                  rng.uniform(12, 22), TREELINE, rng.uniform(2, 5), 8.0))
    w.laterals = [s for s in w.laterals if s is not None]
    trees(rng, w, out, z_lo, z_far - 100, (edge + 2.5, max(edge + 3.0, min(forest) - 1.0)), (6.0, 15.0), p=0.6)
    posts(w, out, z_lo, z_far - 150, edge + 0.6, 40.0)
    if rng.random() < 0.2:
        w.lamps = lamp_row(rng, w, out, z_lo, z_far - 100, edge + 0.8, (35.0, 50.0), True, 7.0)
    houses(rng, w, out, fac, z_lo, z_far - 100, int(rng.integers(0, 2)), (edge + 12.0, 40.0))
    return _finish(w, rng, out, fac, z0, speed0)
