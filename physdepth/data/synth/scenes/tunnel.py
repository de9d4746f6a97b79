"""``tunnel``: a road through a hill, 150–450 m of tunnel with its own lighting (rows of sodium
or white LED fixtures, brighter in the entrance zone, lit by day too), tiled walls, a dark
ceiling and a portal in the hillside. The camera starts anywhere from 90 m before the portal to
the exit, so clips see the approach, the inside and the bright exit. Daylight reaches only a few
metres in; vehicles drive with their lights on."""
from __future__ import annotations

import numpy as np

from physdepth.data.synth.camera import Camera
from physdepth.data.synth.render import SODIUM
from physdepth.data.synth.scenes.layout import BoxList, Facades, centre_line, ground, posts, traffic, trees
from physdepth.data.synth.scenes.rural import VIEW, empty_world, segments
from physdepth.data.synth.scenes.world import PORTAL, TREELINE, WALL, Ceiling, Portal, World, lateral

LED = np.array([1.0, 0.95, 0.86])


def tunnel(rng: np.random.Generator, z0: float, z_hi: float, cam: Camera, speed0: float) -> World:
    """See the module docstring."""
    length = rng.uniform(150.0, 450.0)
    z_in = z0 + rng.uniform(-(length + 10.0), 90.0)
    z_out = z_in + length
    z_lo, z_far = min(z0, z_in) - 60.0, z_hi + VIEW
    cl = centre_line(rng, z_lo, z_far, 0.3, (1 / 1500, 1 / 500))
    gr = ground(rng, z_lo, z_far, cam.height, 0.03, flat=(z_in, z_out))
    one_way = rng.random() < 0.4          # a tube of two lanes in our direction, or a two-way tunnel
    lane_w = rng.uniform(3.3, 3.7)
    height = rng.uniform(5.0, 6.5)
    w = empty_world("tunnel", rng, cl, gr, road_half=lane_w + 0.25, lane_w=lane_w, lanes=1,
                    centre_line="dashed", shoulder=1.0, verge=rng.uniform(2.0, 5.0), fields=False,
                    backdrop=(z_far, rng.uniform(40, 90), rng.uniform(10, 25)),
                    ego_offset=lane_w / 2, lights_always=True)
    wall = w.road_half + w.shoulder
    w.tunnel = (z_in, z_out, wall, height)
    w.laterals += [lateral(s * wall, [(z_in, z_out)], 0.0, height + 0.05, WALL) for s in (-1.0, 1.0)]
    w.laterals += [lateral(s * (wall + 1.5), [(z_in - 50.0, z_in)], 0.0, 3.0, PORTAL) for s in (-1.0, 1.0)]
    w.ceilings.append(Ceiling(z_in, z_out, wall + 0.05, height))
    w.portals.append(Portal(z_in, wall, height, 60.0, rng.uniform(16.0, 30.0)))
    spectrum = SODIUM if rng.random() < 0.5 else LED
    rows = (-1.0, 1.0) if rng.random() < 0.6 else (0.0,)
    step = rng.uniform(8.0, 14.0)
    zs = np.arange(z_in + 2.0, z_out - 2.0, step)
    zz = np.repeat(zs, len(rows))
    side = np.tile(rows, len(zs))
    lamps = np.stack([w.centre_x(zz) + side * (w.road_half - 0.4), w.ground_y(zz) - height + 0.2, zz], 1)
    entrance = lamps[:, 2] < z_in + 60.0          # the entrance zone is lit brighter (eyes adapting)
    level = rng.uniform(2.5, 4.0)
    w.own_lamps = [(lamps[~entrance], level * spectrum), (lamps[entrance], 3.0 * level * spectrum)]
    out = BoxList()
    for a, b in ((z_lo, z_in - 15.0), (z_out + 15.0, z_far - 100.0)):
        if b > a:
            trees(rng, w, out, a, b, (wall + 3.0, 30.0), (8.0, 25.0), p=0.5)
            posts(w, out, a, b, wall - 0.6)
    for side in (-1.0, 1.0):                       # tree lines outside, none over the tunnel
        spans = [(a, min(b, z_in - 5.0)) if a < z_in else (max(a, z_out + 5.0), b)
                 for a, b in segments(rng, z_lo, z_far + 50, 0.8, (100.0, 300.0))]
        line = lateral(side * rng.uniform(20.0, 50.0), spans, 0.0, rng.uniform(10, 20), TREELINE, rng.uniform(2, 5), 9.0)
        if line is not None:
            w.laterals.append(line)
    w.boxes = out.boxes()
    for k, v in Facades().arrays().items():
        setattr(w, k, v)
    same = [w.ego_offset, -w.ego_offset] if one_way else [w.ego_offset]
    w.traffic = traffic(rng, same, [] if one_way else [-w.ego_offset], z0, speed0, w.ego_offset,
                        int(rng.integers(0, 3)), 0 if one_way else int(rng.integers(0, 4)))
    return w
