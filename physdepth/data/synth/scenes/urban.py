"""``intersection``: a wide multi-lane urban road (two or three lanes each way) meeting a cross
road, blocks of buildings on both sides, lamps on both kerbs, zebra crossings, traffic lights,
cars queued at a red light, oncoming, leading and crossing traffic."""
from __future__ import annotations

import numpy as np

from physdepth.data.synth.camera import Camera
from physdepth.data.synth.scene import POLE
from physdepth.data.synth.scenes.layout import (BoxList, Facades, centre_line, ground, heading, lamp_row,
                                                on_road, traffic, vehicle)
from physdepth.data.synth.scenes.rural import VIEW, empty_world
from physdepth.data.synth.scenes.world import BUILDING, SIGNAL, Vehicle, World


def _blocks(rng, w: World, out: BoxList, fac: Facades, z_lo: float, z_hi: float, setback: float,
            skip: tuple[float, float]) -> None:
    """Buildings 15–45 m long, 12–30 m deep and 8–35 m high on both sides, narrow alleys
    between, none across the cross road (``skip``)."""
    for side in (-1.0, 1.0):
        z = z_lo
        while z < z_hi:
            length = rng.uniform(15.0, 45.0)
            a, b = z, z + length
            if b > skip[0] and a < skip[1]:           # the block stops at the cross street
                a, b = (a, skip[0]) if a < skip[0] else (skip[1], skip[1] + length)
            if b - a > 4.0:
                h, depth = rng.uniform(8.0, 35.0), rng.uniform(12.0, 30.0)
                bid = fac.add(rng, h)
                zc = 0.5 * (a + b)
                ell = side * (setback + rng.uniform(0.0, 1.5) + depth / 2)
                out.add(on_road(w, zc, ell, h / 2), (depth / 2, h / 2, (b - a) / 2), heading(w, zc), BUILDING,
                        fac.colour[bid], bid)
            z = b + (rng.uniform(2.0, 6.0) if rng.random() < 0.3 else 0.0)


def intersection(rng: np.random.Generator, z0: float, z_hi: float, cam: Camera, speed0: float) -> World:
    """See the module docstring; the cross road is 10 m behind to 90 m ahead of the start."""
    z_lo, z_far = z0 - 60.0, z_hi + VIEW
    cl = centre_line(rng, z_lo, z_far, 0.0, (0.0, 0.0))
    gr = ground(rng, z_lo, z_far, cam.height, 0.0)
    lanes, lane_w = int(rng.integers(2, 4)), rng.uniform(3.1, 3.5)
    sidewalk = rng.uniform(2.5, 4.5)
    zc, half = z0 + rng.uniform(-10.0, 90.0), rng.uniform(6.0, 11.0)
    ego_lane = int(rng.integers(lanes))
    w = empty_world("intersection", rng, cl, gr, road_half=lanes * lane_w + 0.2, lane_w=lane_w, lanes=lanes,
                    centre_line="double", shoulder=60.0, verge=0.0, fields=False, sidewalk=sidewalk,
                    cross=(zc, half), backdrop=(z_far + 40.0, rng.uniform(15, 40), rng.uniform(5, 15)),
                    ego_offset=(ego_lane + 0.5) * lane_w)
    out, fac = BoxList(), Facades()
    setback = w.road_half + sidewalk
    skip = (zc - half - sidewalk, zc + half + sidewalk)
    _blocks(rng, w, out, fac, z_lo, z_far, setback, skip)
    for side in (-1.0, 1.0):                      # blocks along the cross street
        for zz in (skip[0] - 14.0, skip[1] + 14.0):
            x = setback + 35.0
            while x < 160.0:
                length, h = rng.uniform(15.0, 40.0), rng.uniform(8.0, 35.0)
                bid = fac.add(rng, h)
                out.add(on_road(w, zz, side * (x + length / 2), h / 2), (length / 2, h / 2, 12.0), 0.0, BUILDING,
                        fac.colour[bid], bid)
                x += length + rng.uniform(0.0, 6.0)
    w.lamps = lamp_row(rng, w, out, z_lo, z_far - 100, w.road_half + 0.6, (18.0, 26.0), True, 8.5)
    red = rng.random() < 0.5
    signals = []
    z_stop = zc - half - 6.0
    for side in (-1.0, 1.0):                      # the lights that face us, at the stop line
        ell = side * (w.road_half + 0.8)
        out.add(on_road(w, z_stop, ell, 2.5), (0.08, 2.5, 0.08), 0.0, POLE, (0.2,) * 3)
        top = on_road(w, z_stop, ell, 5.45)
        out.add(top, (0.18, 0.5, 0.15), 0.0, SIGNAL, (0.05,) * 3, tail=red)
        lamp = top + [0.0, -0.33 if red else 0.33, -0.16]
        signals.append([lamp[0], lamp[1], lamp[2] + 0.01, float(red)])
    w.signals = np.array(signals)
    ours = [(k + 0.5) * lane_w for k in range(lanes)]
    theirs = [-x for x in ours]
    cars: list[Vehicle] = []
    if red:                                       # queued at the light: static, brake lights on
        for lane in ours:
            for k in range(int(rng.integers(0, 4))):
                z = z_stop - 3.0 - k * 6.5
                if lane == w.ego_offset and z < z_hi + 12.0:
                    break                         # never in the camera's way
                car = vehicle(rng, lane, z, 0.0)
                cars.append(car)
        for _ in range(int(rng.integers(1, 4))):  # the cross road has green
            direction = rng.choice([-1.0, 1.0])
            lane = zc + direction * rng.uniform(1.5, half - 1.5)
            x0 = float(w.centre_x(zc)) - direction * rng.uniform(5.0, 70.0)
            car = vehicle(rng, x0, lane, direction * rng.uniform(6.0, 14.0))
            car.cross = True
            cars.append(car)
    cars += traffic(rng, [] if red else ours, theirs, z0, speed0, w.ego_offset,
                    int(rng.integers(0, 3)), int(rng.integers(1, 6)))
    for car in cars:
        car.head = car.speed != 0                # queued cars wait with brake lights, beams dipped off
    w.traffic = cars
    w.boxes = out.boxes()
    for k, v in fac.arrays().items():
        setattr(w, k, v)
    return w

