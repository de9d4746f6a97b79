"""Materials, lights and emitters of the open scene types (the canyon's physics, render.py).

The image formation is the canyon's: Lambertian surfaces under sun, sky, ambient, street lamps,
the ego car's low beams and, new here, the other vehicles' low beams and the scene's own lamps
(tunnel lighting, lit by day too), every light path and the viewing path attenuated by
Beer–Lambert extinction, airlight added, point emitters splatted. Inside a tunnel the daylight
(sun, sky, ambient) fades in from the portals over a few metres; boxes cast no shadows.
"""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np

from physdepth.data.synth.render import (HEADLIGHT, SODIUM, Condition, _band, _facade_texture, _fbm,
                                         _hash01, _headlights, _lamps, _sky_radiance, _wet_reflection,
                                         LAMP_REACH)
from physdepth.data.synth.scene import CAR, POLE, ROAD, SIDEWALK, SKY, Hits
from physdepth.data.synth.scenes.world import (BUILDING, CEILING, FIELD, GRASS, GRAVEL, HEDGE, HILLS,
                                               PORTAL, POST, RAIL, SIGNAL, TREE, TREELINE, TRUNK, WALL,
                                               OBoxes, World)

HEAD_RADIANCE = 4.0          # a lit headlight lens (saturates the sensor in every condition)
TAIL_ALWAYS = 0.6            # tail-light radiance when lights are on without the condition's (tunnels)
SIGNAL_RADIANCE = 1.5
BEAM_REACH = 70.0            # m: other vehicles' beams are drawn when they are this close ahead,
MAX_BEAMS = 2                # for the nearest two (each costs as much as our own beams), and reach this far
OWN_LAMP_REACH = 16.0        # m: a tunnel fixture's light is windowed to zero at this range
_RED, _GREEN = np.array([1.0, 0.05, 0.03]), np.array([0.1, 1.0, 0.45])


def local_coords(boxes: OBoxes, idx: np.ndarray, points: np.ndarray, normal: np.ndarray):
    """Box-frame coordinates of hits on boxes ``idx``: position in [0, 1]³ (x across, y top
    → bottom, z back → front) and the normal in the box frame."""
    cy, sy = np.cos(boxes.yaw[idx]), np.sin(boxes.yaw[idx])
    rel = points - boxes.centre[idx]
    loc = np.stack([cy * rel[:, 0] - sy * rel[:, 2], rel[:, 1], sy * rel[:, 0] + cy * rel[:, 2]], 1)
    nl = np.stack([cy * normal[:, 0] - sy * normal[:, 2], normal[:, 1], sy * normal[:, 0] + cy * normal[:, 2]], 1)
    return (loc + boxes.half[idx]) / (2 * boxes.half[idx]), nl


def tail_radiance(w: World, cond: Condition) -> float:
    """Radiance of a lit tail light: the condition's, or TAIL_ALWAYS where lights are always on."""
    if cond.lights_on and cond.tail_radiance > 0:
        return cond.tail_radiance
    return TAIL_ALWAYS if w.lights_always else 0.0


def heads_on(w: World, cond: Condition) -> bool:
    """Whether the other vehicles drive with their headlights on."""
    return cond.headlight_intensity > 0 or w.lights_always


def materials(w: World, boxes: OBoxes, hits: Hits, points: np.ndarray, footprint: np.ndarray,
              cond: Condition) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Albedo (N, 3), emission (N, 3) and a wetness mask (N,) of every hit."""
    n = hits.t.size
    alb = np.zeros((n, 3), np.float32)
    emit = np.zeros((n, 3), np.float32)
    mat = hits.mat
    px, py, pz = points[:, 0], points[:, 1], points[:, 2]
    tx, tz = px + w.tex_offset[0], pz + w.tex_offset[1]

    g = np.flatnonzero(mat == ROAD)
    if g.size:
        alb[g] = _road(w, px[g], pz[g], tx[g], tz[g], footprint[g])[:, None] * np.array([1.0, 1.0, 1.02])
    s = np.flatnonzero(mat == SIDEWALK)
    if s.size:
        tex = _fbm(tx[s], tz[s], (0.1, 0.6), footprint[s])
        a = 0.32 * (1 + 0.3 * tex)
        joint = np.maximum(_band(tx[s] % 1.0, 0.0, 0.03, footprint[s]), _band(tz[s] % 1.0, 0.0, 0.03, footprint[s]))
        alb[s] = (a * (1 - 0.4 * joint))[:, None] * np.array([1.0, 0.98, 0.95])
    s = np.flatnonzero(mat == GRAVEL)
    if s.size:
        alb[s] = (0.24 * (1 + 0.4 * _fbm(tx[s], tz[s], (0.05, 0.3), footprint[s])))[:, None] * np.array([1.0, 0.94, 0.82])
    s = np.flatnonzero(mat == GRASS)
    if s.size:
        alb[s] = w.grass_colour * (1 + 0.5 * _fbm(tx[s], tz[s], (0.1, 0.6, 3.0), footprint[s]))[:, None]
    s = np.flatnonzero(mat == FIELD)
    if s.size:
        alb[s] = _field(w, px[s], pz[s], tx[s], tz[s], footprint[s])
    s = np.flatnonzero(mat == HEDGE)
    if s.size:                                 # hedge boxes: leaves over the two horizontal axes
        alb[s] = np.array([0.07, 0.15, 0.05]) * (1 + 0.6 * _fbm(tx[s] + tz[s], py[s] * 1.3, (0.12, 0.5), footprint[s]))[:, None]
    for m, colour, scales, amp in ((TREELINE, (0.06, 0.12, 0.05), (0.3, 1.2, 4.0), 0.7),
                                   (HILLS, (0.13, 0.17, 0.11), (2.0, 10.0), 0.5),
                                   (CEILING, (0.12, 0.12, 0.12), (0.2, 1.5), 0.3)):
        s = np.flatnonzero(mat == m)
        if s.size:
            tex = _fbm(hits.u[s] + w.tex_offset[1], py[s] * 1.3, scales, footprint[s])
            alb[s] = np.asarray(colour) * (1 + amp * tex)[:, None]
    s = np.flatnonzero(mat == RAIL)
    if s.size:
        h = w.ground_y(pz[s]) - py[s]
        groove = _band(h % 0.33, 0.14, 0.19, footprint[s])
        alb[s] = (0.5 - 0.25 * groove + 0.05 * _fbm(tz[s], h, (0.3,), footprint[s]))[:, None] * np.array([1.0, 1.0, 1.03])
    s = np.flatnonzero(mat == WALL)
    if s.size:
        alb[s] = _tunnel_wall(w, pz[s], py[s], tz[s], footprint[s])
    s = np.flatnonzero(mat == PORTAL)
    if s.size:
        h = w.ground_y(pz[s]) - py[s]
        a = 0.36 * (1 + 0.3 * _fbm(tx[s], h, (0.2, 1.0), footprint[s]))
        face = np.where((h > 8.0)[:, None], np.array([0.14, 0.18, 0.1]), np.array([1.0, 0.97, 0.92]) * a[:, None])
        alb[s] = face
    s = np.flatnonzero(np.isin(mat, (CAR, POLE, TREE, TRUNK, POST, BUILDING, SIGNAL)) & (hits.idx >= 0))
    if s.size:
        _box_materials(w, boxes, hits, points, s, footprint[s], cond, alb, emit)
    if w.own_lamps and (s := np.flatnonzero(mat == CEILING)).size:
        for pos, rgb in w.own_lamps:       # the fixtures' lit diffusers (1.2 × 0.5 m) on the ceiling
            if len(pos) == 0:
                continue
            pos = pos[np.argsort(pos[:, 2], kind="stable")]
            j = np.searchsorted(pos[:, 2], pz[s])
            near = np.zeros(s.size, bool)
            for k in (-2, -1, 0, 1):       # the fixtures of the nearest rows in z (two per row at most)
                lp = pos[np.clip(j + k, 0, len(pos) - 1)]
                near |= (np.abs(pz[s] - lp[:, 2]) < 0.6) & (np.abs(px[s] - lp[:, 0]) < 0.25)
            emit[s[near]] = rgb * 0.04
    wet = np.zeros(n, bool)
    if cond.wet:
        wet[(mat == ROAD) | (mat == SIDEWALK) | (mat == GRAVEL)] = True
        if w.tunnel is not None:               # the road under the tunnel's roof stays dry
            z_in, z_out, half, _ = w.tunnel
            wet &= ~((pz > z_in + 5.0) & (pz < z_out - 5.0))
        alb[wet] *= 0.55
    return alb, emit, wet


def _road(w: World, x, z, tx, tz, fp) -> np.ndarray:
    tex = _fbm(tx, tz, (0.08, 0.35, 2.5), fp)
    a = 0.11 * (1 + 0.45 * tex)
    ell = w.offset(x, z)
    line = np.zeros_like(a)
    if w.centre_line == "dashed":
        line = _band(ell, -0.08, 0.08, fp) * _band(z % 9.0, 0.0, 3.0, fp)
    elif w.centre_line == "double":
        line = np.maximum(_band(ell, 0.07, 0.19, fp), _band(ell, -0.19, -0.07, fp))
    for k in range(1, w.lanes):                # dashed lines between lanes of one direction
        lane = _band(np.abs(ell), k * w.lane_w - 0.07, k * w.lane_w + 0.07, fp) * _band(z % 12.0, 0.0, 3.0, fp)
        line = np.maximum(line, lane)
    if w.sidewalk == 0:                        # solid edge lines
        line = np.maximum(line, _band(np.abs(ell), w.road_half - 0.32, w.road_half - 0.17, fp))
    if w.cross is not None:
        zc, half = w.cross
        inside = np.abs(z - zc) <= half
        line = np.where(inside, 0.0, line)
        stripes = _band(ell % 1.2, 0.0, 0.6, fp) * (np.abs(ell) < w.road_half - 0.3)
        for lo in (zc - half - 4.0, zc + half + 1.0):    # zebra crossings
            line = np.maximum(line, stripes * _band(z, lo, lo + 3.0, fp))
        stop = _band(z, zc - half - 5.6, zc - half - 5.2, fp) * (ell > 0.2) * (ell < w.road_half - 0.3)
        line = np.maximum(line, stop)
    return a + line * (0.6 * (1 + 0.2 * tex) - a)


def _field(w: World, x, z, tx, tz, fp) -> np.ndarray:
    """Fields in parcels of 40–80 m: ploughed soil, crops in rows along the road, or stubble."""
    ell = w.offset(x, z)
    parcel = np.floor(z / 55.0).astype(np.int64), np.floor(ell / 45.0).astype(np.int64)
    kind = _hash01(parcel[0], parcel[1], 17)
    soil = np.array([0.24, 0.18, 0.12], np.float32)
    tex = _fbm(tx, tz, (0.15, 0.8, 5.0), fp)
    rows = _band(np.abs(ell) % 0.75, 0.0, 0.3, np.maximum(fp, 1e-3))
    crop = w.field_colour * (0.8 + 0.4 * _hash01(parcel[0], parcel[1], 5))[:, None]
    out = np.where((kind < 0.35)[:, None], soil * (1 + 0.4 * tex)[:, None],
                   np.where((kind < 0.75)[:, None], crop + rows[:, None] * (soil - crop),
                            np.array([0.42, 0.36, 0.2]) * (1 + 0.3 * tex)[:, None]))
    return out.astype(np.float32)


def _tunnel_wall(w: World, z, y, tz, fp) -> np.ndarray:
    h = w.ground_y(z) - y
    # tile joints, box-filtered like the lane markings (no aliasing from frame to frame)
    joint = np.maximum(_band(tz % 0.6, 0.0, 0.02, fp), _band(h % 0.3, 0.0, 0.02, fp))
    stains = _fbm(tz, h, (0.3, 1.5, 6.0), fp)
    lower = (0.58 - 0.23 * joint) * (1 + 0.35 * stains)
    upper = 0.16 * (1 + 0.5 * stains)
    a = np.where(h < 3.2, lower, upper)
    return (a[:, None] * np.array([1.0, 0.98, 0.93])).astype(np.float32)


def _box_materials(w: World, boxes: OBoxes, hits: Hits, points, sel, fp, cond, alb, emit) -> None:
    building = boxes.kind[hits.idx[sel]] == BUILDING
    if building.any():                         # facades (the canyon's texture), no box frame needed
        b = np.flatnonzero(building)
        sb, ib, p = sel[b], hits.idx[sel[b]], points[sel[b]]
        # turned by less than 60°: a face whose normal runs along x extends along z
        u = np.where(np.abs(hits.normal[sb, 0]) > 0.5, p[:, 2], p[:, 0]) + w.tex_offset[1]
        h = boxes.centre[ib, 1] + boxes.half[ib, 1] - p[:, 1]        # above the box's base
        _facade_texture(w, boxes.tex[ib], u, h, fp[b], cond, alb, emit, sb)
        rest = np.flatnonzero(~building)
        sel, fp = sel[rest], fp[rest]
        if sel.size == 0:
            return
    i = hits.idx[sel]
    rel, nl = local_coords(boxes, i, points[sel], hits.normal[sel].astype(np.float64))
    kind = boxes.kind[i]
    a = boxes.colour[i].copy()
    p = points[sel]
    crown = np.flatnonzero(kind == TREE)
    if crown.size:                             # leaves: strong noise at three sizes
        a[crown] *= (1 + 0.8 * _fbm(p[crown, 0] + p[crown, 2], p[crown, 1], (0.15, 0.5, 1.5), fp[crown]))[:, None]
    car = kind == CAR
    if car.any():
        c = np.flatnonzero(car)
        a[c] *= (1 + 0.1 * _fbm(p[c, 0] + p[c, 2], p[c, 1], (0.15,), fp[c]))[:, None]
    a[car & (rel[:, 1] < 0.42) & (rel[:, 2] > 0.15) & (rel[:, 2] < 0.85)] = 0.05     # cabin windows
    a[car & (rel[:, 1] > 0.8)] = 0.03                                                # wheels
    post = kind == POST
    a[post & (rel[:, 1] > 0.08) & (rel[:, 1] < 0.2)] = (0.8, 0.35, 0.05)            # the reflector
    alb[sel] = a
    lamp_zone = (rel[:, 1] > 0.35) & (rel[:, 1] < 0.55) & ((rel[:, 0] < 0.2) | (rel[:, 0] > 0.8))
    rear = car & (nl[:, 2] < -0.5) & lamp_zone & boxes.tail[i]
    front = car & (nl[:, 2] > 0.5) & (rel[:, 1] > 0.5) & (rel[:, 1] < 0.68) & \
        ((rel[:, 0] < 0.22) | (rel[:, 0] > 0.78)) & boxes.head[i]
    alb[sel[rear]] = [0.4, 0.03, 0.02]
    tail = tail_radiance(w, cond)
    if tail > 0:
        emit[sel[rear]] = tail * np.array([1.0, 0.04, 0.02])
    if heads_on(w, cond):
        emit[sel[front]] = HEAD_RADIANCE * HEADLIGHT
    s = np.flatnonzero((kind == SIGNAL) & (nl[:, 2] < -0.5) & (rel[:, 1] < 0.3))
    if s.size:                                 # the lit lamp of a traffic light faces the camera
        red = boxes.tail[i[s]]
        emit[sel[s]] = SIGNAL_RADIANCE * np.where(red[:, None], _RED, _GREEN)


# ----------------------------------------------------------------------------------- lighting
def daylight(w: World, p: np.ndarray) -> np.ndarray:
    """Share (N,) of the open sky's light reaching points p: 1 outside, fading to 0 a few metres
    into a tunnel (the light entering through the portals)."""
    if w.tunnel is None:
        return np.ones(len(p), np.float32)
    z_in, z_out, half, height = w.tunnel
    out = np.ones(len(p), np.float32)
    k = np.flatnonzero((p[:, 2] > z_in) & (p[:, 2] < z_out))        # the cheap test first
    z = p[k, 2]
    inside = (np.abs(w.offset(p[k, 0], z)) < half + 0.05) & (p[k, 1] > w.ground_y(z) - height - 0.05)
    out[k[inside]] = np.exp(-np.minimum(z - z_in, z_out - z)[inside] / 6.0)
    return out


def airlight_share(w: World, hits: Hits, samples: int = 1) -> np.ndarray:
    """Share (N,) of the condition's airlight scattered into each viewing ray: the daylight
    share averaged along the ray (in a tunnel the air scatters little daylight; 1 outside)."""
    if w.tunnel is None:
        return np.ones(hits.t.size, np.float32)
    t = np.where(np.isfinite(hits.t), hits.t, 0.0)
    acc = np.zeros(hits.t.size, np.float32)
    for k in range(samples):
        acc += daylight(w, hits.origin + ((k + 0.5) / samples * t)[:, None] * hits.dirs)
    return acc / samples


def _near(lamps: np.ndarray, cam_z: float) -> np.ndarray:
    dz = lamps[:, 2] - cam_z
    return lamps[(dz > -LAMP_REACH) & (dz < 150.0 + LAMP_REACH)]


def vehicle_poses(w: World, boxes: OBoxes) -> list[np.ndarray]:
    """Camera-like poses (4, 4) of the moving vehicles with headlights: the render's low-beam
    model (headlight offsets in a camera frame) placed so the lamps sit on the front face."""
    out = []
    for k in np.flatnonzero(boxes.head & boxes.moving & (boxes.kind == CAR)):
        cy, sy = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
        rot = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        c = boxes.centre[k]
        ground = c[1] + boxes.half[k, 1] + 0.12
        pose = np.eye(4)
        pose[:3, :3] = rot
        # the render's lamps sit 1.8 m ahead of and 0.8 m below the pose: put them on the front face, 0.65 m up
        pose[:3, 3] = c + rot @ np.array([0.0, 0.0, boxes.half[k, 2] - 1.8 + 0.02])
        pose[1, 3] = ground - 0.65 - 0.8
        out.append(pose)
    return out


def irradiance(w: World, boxes: OBoxes, hits: Hits, p: np.ndarray, c2w: np.ndarray, cond: Condition) -> np.ndarray:
    """Irradiance (N, 3) at every surface point from all light sources of the condition and scene."""
    nrm = hits.normal
    e = np.zeros(p.shape, np.float32)
    beta = cond.beta.astype(np.float32)
    open_sky = daylight(w, p)
    if any(cond.sky):
        up = np.clip(-nrm[:, 1], 0, 1)
        e += np.outer((0.5 + 0.5 * up) * open_sky, cond.sky).astype(np.float32)
    if any(cond.ambient):
        e += np.outer(open_sky, cond.ambient).astype(np.float32)
    if any(cond.sun):
        cos = np.maximum(nrm @ w.sun_dir.astype(np.float32), 0.0)
        e += np.outer(cos * open_sky, cond.sun).astype(np.float32)
    cam_z = float(c2w[2, 3])
    if cond.lamp_intensity > 0 and len(w.lamps):
        e += _lamps(p, nrm, _near(w.lamps, cam_z), (cond.lamp_intensity * SODIUM).astype(np.float32), beta)
    for pos, rgb in w.own_lamps:      # low fixtures close to the walls: a shorter reach
        near = _near(pos, cam_z)
        if len(near):
            e += _lamps(p, nrm, near, np.asarray(rgb, np.float32), beta, OWN_LAMP_REACH)
    if cond.headlight_intensity > 0:
        _headlights(p, nrm, c2w, cond, e)
        poses = [q for q in vehicle_poses(w, boxes) if -10.0 < q[2, 3] - c2w[2, 3] < BEAM_REACH]
        poses.sort(key=lambda q: abs(q[2, 3] - c2w[2, 3]))
        # another vehicle's pair of lamps as one of twice the intensity between them (half the
        # cost; the same beam but for the first metres in front of it)
        offsets = np.asarray(cond.headlight_offsets, np.float64)
        beams = replace(cond, headlight_offsets=(tuple(offsets.mean(0)),),
                        headlight_intensity=cond.headlight_intensity * len(offsets))
        for pose in poses[:MAX_BEAMS]:
            # points ahead of the vehicle and within BEAM_REACH of it, the beams windowed to zero
            # there as the street lamps are (render._lamps): the rest cannot be lit
            rel = p - pose[:3, 3].astype(np.float32)
            r2 = (rel * rel).sum(1)
            ahead = np.flatnonzero((rel @ pose[:3, 2].astype(np.float32) > 0.5) & (r2 < BEAM_REACH ** 2))
            if ahead.size:
                part = np.zeros((ahead.size, 3), np.float32)
                _headlights(p[ahead], nrm[ahead], pose, beams, part)
                q = r2[ahead] / BEAM_REACH ** 2
                e[ahead] += part * (np.maximum(1.0 - q * q, 0.0) ** 2)[:, None]
    return e


def shade(w: World, boxes: OBoxes, hits: Hits, c2w: np.ndarray, K: np.ndarray, cond: Condition) -> np.ndarray:
    """Noise-free linear radiance (H, W, 3) reaching the camera, before glare and sensor."""
    p = hits.points.astype(np.float32)
    ray_len = np.linalg.norm(hits.dirs, axis=1)
    dist = np.where(np.isfinite(hits.t), hits.t, 0.0) * ray_len
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, hits.dirs)) / ray_len
    footprint = dist / K[0, 0] / np.maximum(cos_inc, 0.05)
    alb, emit, wet = materials(w, boxes, hits, p.astype(np.float64), footprint, cond)
    surf = alb / np.pi * irradiance(w, boxes, hits, p, c2w, cond) + emit
    if cond.wet:
        # only lamps ahead can mirror in the road ahead (the canyon's 40 m behind are skipped)
        dz = w.lamps[:, 2] - c2w[2, 3]
        surf += _wet_reflection(SimpleNamespace(lamps=w.lamps[(dz > 0) & (dz < 100.0)]), hits, p, wet, c2w, cond)
    trans = np.exp(-np.outer(dist, cond.beta).astype(np.float32))
    out = surf * trans + np.asarray(cond.airlight) * (1 - trans) * airlight_share(w, hits)[:, None]
    sky = hits.mat == SKY
    if sky.any():
        clear = np.exp(-cond.beta_fog * 3000.0)
        out[sky] = _sky_radiance(cond, hits.dirs[sky]) * clear + np.asarray(cond.airlight) * (1 - clear)
    return out.reshape(hits.height, hits.width, 3)


def emitters(w: World, boxes: OBoxes, c2w: np.ndarray, cond: Condition) -> tuple[np.ndarray, np.ndarray]:
    """World positions (E, 3) and radiant intensities (E, 3) towards the camera of the point
    emitters: lamp heads, tunnel fixtures, tail lights, oncoming headlights, traffic lights."""
    pos, inten = [], []
    cam_z = float(c2w[2, 3])
    if cond.lamp_intensity > 0 and len(w.lamps):
        lamps = _near(w.lamps, cam_z)
        pos.append(lamps + np.array([0, 0.05, 0]))
        inten.append(np.tile(cond.lamp_intensity * 0.02 * SODIUM, (len(lamps), 1)))
    for lamps, rgb in w.own_lamps:
        lamps = _near(lamps, cam_z)
        pos.append(lamps + np.array([0, 0.05, 0]))
        inten.append(np.tile(0.02 * np.asarray(rgb), (len(lamps), 1)))
    cars = np.flatnonzero(boxes.kind == CAR)
    tail = tail_radiance(w, cond)
    cam = c2w[:3, 3]
    for k in cars:
        cy, sy = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
        rot = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        hx, hy, hz = boxes.half[k]
        for fx in (-0.8, 0.8):
            if boxes.tail[k] and tail > 0:
                pos.append((boxes.centre[k] + rot @ [fx * hx, -hy + 0.9 * hy, -hz - 0.01])[None])
                inten.append((tail * 0.07 * np.array([1.0, 0.04, 0.02]))[None])
            if boxes.head[k] and heads_on(w, cond):
                lamp = boxes.centre[k] + rot @ [fx * hx, -hy + 1.18 * hy, hz + 0.01]
                v = rot.T @ (cam - lamp)                    # the camera seen from the lamp's frame
                prof = 0.0
                if v[2] > 1e-3:
                    sx, sy_ = cond.headlight_spread
                    tx, ty = v[0] / v[2], v[1] / v[2] - cond.headlight_tilt
                    vert = ty / (0.25 * sy_) if ty < 0 else ty / sy_
                    prof = float(np.exp(-(tx / sx) ** 2 - vert * vert))
                # the lens glows (0.2 sr-equivalent) plus the beam when the camera is in it
                strength = max(cond.headlight_intensity, 20.0) * (0.01 + 0.5 * prof)
                pos.append(lamp[None])
                inten.append((strength * HEADLIGHT)[None])
    for x, y, z, red in w.signals:
        pos.append(np.array([[x, y, z - 0.01]]))
        inten.append((SIGNAL_RADIANCE * 0.02 * (_RED if red else _GREEN))[None])
    if not pos:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pos), np.concatenate(inten)
