"""Image formation for the synthetic street world: materials, lights, atmosphere, sensor.

All shading is in linear radiance per RGB channel (effective wavelengths 650 / 550 / 450 nm).
Surfaces are Lambertian, L = ρ/π · E + emission, with irradiance E from the sun and sky (day), and
at night from street lamps (sodium spectrum), headlights (spot cones moving with the camera) and a
faint bluish ambient; every point light is attenuated by 1/r² and by Beer–Lambert extinction
exp(−β_c r) on its way to the surface. Along the viewing ray the radiance is attenuated again and
airlight is added, L_cam = L·exp(−β_c d) + A_c·(1 − exp(−β_c d)), with β_c = β_R·(550/λ_c)⁴ + β_fog.
Point emitters are splatted with occlusion, a linear glare PSF (lens + forward scatter in fog)
spreads bright sources, rain adds streaks and wet-road reflections, and a sensor with exposure,
per-channel quantum efficiency, shot and read noise, white balance, gamma and 8-bit
quantisation produces the image.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from physdepth.data.synth.scene import (CAR, CURB, FACADE, GROUND_Y, POLE, ROAD, SIDEWALK, SKY, Hits,
                          Street)
from physdepth.errors import UserError

# The synthetic world's version: bump it whenever a change makes any rendered sample differ
# (scene, shading, sensor, sampling). The on-disk render cache (physdepth/data/synth/cache.py)
# keys on it, and on a digest of the render code besides, so a stale sample is never served.
WORLD_VERSION = 1

WAVELENGTHS_NM = np.array([650.0, 550.0, 450.0])
RAYLEIGH_RATIO = (550.0 / WAVELENGTHS_NM) ** 4          # β_c / β_550 for a λ⁻⁴ scatterer
SODIUM = np.array([1.0, 0.48, 0.08])                     # high-pressure sodium lamp, RGB
WARM_WINDOW = np.array([1.0, 0.72, 0.42])
HEADLIGHT = np.array([1.0, 0.97, 0.9])


@dataclass(frozen=True)
class Condition:
    """Physical knobs of one weather / lighting condition (radiometric units are arbitrary but
    consistent; exposure maps them to the sensor)."""
    name: str
    sun: tuple = (0.0, 0.0, 0.0)            # sun irradiance on a surface facing it
    sky: tuple = (0.0, 0.0, 0.0)            # sky irradiance on an up-facing surface
    sky_zenith: tuple = (0.0, 0.0, 0.0)     # sky radiance seen by the camera
    sky_horizon: tuple = (0.0, 0.0, 0.0)
    ambient: tuple = (0.0, 0.0, 0.0)        # direction-less fill light (night: faint, bluish)
    lamp_intensity: float = 0.0             # street lamp radiant intensity (× SODIUM), per sr
    headlight_intensity: float = 0.0        # on the beam axis, per sr
    headlight_offsets: tuple = ((-0.75, 0.8, 1.8), (0.75, 0.8, 1.8))   # camera frame (m)
    headlight_spread: tuple = (0.38, 0.09)  # beam half-widths, tan(angle) horizontally / vertically
    headlight_tilt: float = 0.03            # beam points this much (tan) below the optical axis
    window_radiance: float = 0.0            # lit window emission (× WARM_WINDOW)
    tail_radiance: float = 0.0              # tail / brake light emission (red)
    beta_rayleigh: float = 0.0              # extinction at 550 nm of the λ⁻⁴ part (1/m)
    beta_fog: float = 0.0                   # wavelength-neutral extinction (1/m)
    airlight: tuple = (0.0, 0.0, 0.0)       # A_c: radiance of an infinitely deep atmosphere
    glare: tuple = ((2.0, 0.02), (9.0, 0.01))   # (sigma in px at 320 wide, weight) of the glare PSF
    rain: float = 0.0                       # rain streak density (0 = dry)
    wet: bool = False                       # wet road: darker, with mirror-like reflections
    exposure: float = 1.0                   # radiance that maps to full scale
    full_well: float = 6000.0               # electrons at full scale
    read_noise: float = 3.0                 # electrons rms
    qe: tuple = (0.55, 0.65, 0.38)          # quantum efficiency per channel (blue weakest)
    gamma: float = 2.2
    lights_on: bool = False                 # parked-car tail lights, brake lights

    @property
    def beta(self) -> np.ndarray:
        """Extinction coefficient per channel (1/m): Rayleigh λ⁻⁴ part + neutral fog."""
        return self.beta_rayleigh * RAYLEIGH_RATIO + self.beta_fog


_DAY = Condition("day", sun=(2.3, 2.2, 2.0), sky=(0.55, 0.65, 0.85), sky_zenith=(0.25, 0.42, 0.8),
                 sky_horizon=(0.65, 0.75, 0.9), beta_rayleigh=0.0015, beta_fog=0.0005,
                 airlight=(0.6, 0.7, 0.85), exposure=0.9, glare=((2.0, 0.01), (9.0, 0.004)))
_NIGHT = Condition("night", ambient=(0.0006, 0.0009, 0.0018), sky_zenith=(0.0015, 0.0015, 0.0025),
                   sky_horizon=(0.006, 0.004, 0.003), lamp_intensity=9.0, headlight_intensity=90.0,
                   window_radiance=0.012, tail_radiance=0.2, beta_rayleigh=0.002, beta_fog=0.001,
                   airlight=(0.004, 0.003, 0.002), exposure=0.025, lights_on=True)
_FOG = replace(_DAY, name="fog", sun=(0.5, 0.5, 0.5), sky=(0.9, 0.92, 0.95), sky_zenith=(0.62, 0.64, 0.67),
               sky_horizon=(0.62, 0.64, 0.67), beta_fog=0.03, airlight=(0.62, 0.64, 0.67),
               headlight_intensity=90.0, tail_radiance=3.0, lights_on=True, exposure=0.85,
               glare=((2.5, 0.02), (14.0, 0.03)))
_RAIN = Condition("rain", sky=(0.06, 0.07, 0.085), sky_zenith=(0.03, 0.035, 0.045), sky_horizon=(0.05, 0.055, 0.065),
                  ambient=(0.004, 0.0045, 0.006), lamp_intensity=9.0, headlight_intensity=90.0,
                  window_radiance=0.03, tail_radiance=0.6, beta_rayleigh=0.002, beta_fog=0.008,
                  airlight=(0.045, 0.048, 0.056), rain=1.0, wet=True, exposure=0.08, lights_on=True,
                  glare=((2.0, 0.03), (10.0, 0.02)))
_NIGHT_FOG = replace(_NIGHT, name="night-fog", beta_fog=0.03, airlight=(0.006, 0.0042, 0.0022),
                     glare=((3.0, 0.03), (16.0, 0.05)))
_NIGHT_RAIN = replace(_NIGHT, name="night-rain", rain=1.0, wet=True, beta_fog=0.006,
                      airlight=(0.006, 0.0045, 0.003), glare=((2.0, 0.03), (10.0, 0.02)))
CONDITIONS: dict[str, Condition] = {c.name: c for c in (_DAY, _NIGHT, _FOG, _RAIN, _NIGHT_FOG, _NIGHT_RAIN)}


def get_condition(name: str | Condition) -> Condition:
    """Look a condition up by name; unknown names raise UserError listing the known ones."""
    if isinstance(name, Condition):
        return name
    if name not in CONDITIONS:
        raise UserError(f"unknown synthetic condition {name!r}; known: {', '.join(CONDITIONS)}")
    return CONDITIONS[name]


# ----------------------------------------------------------------------------------- textures
_N = 256
_TABLE = np.random.default_rng(20240607).random((_N, _N)).astype(np.float32)
_TABLE_PAD = np.pad(_TABLE, ((0, 1), (0, 1)), mode="wrap").ravel()   # so +1 never wraps


def value_noise(u: np.ndarray, v: np.ndarray, scale: float) -> np.ndarray:
    """Smooth value noise in [0, 1] with feature size `scale` (m), a function of world position
    (period 256·scale)."""
    x = (np.asarray(u, np.float32) * np.float32(1.0 / scale)) % _N
    y = (np.asarray(v, np.float32) * np.float32(1.0 / scale)) % _N
    ix, iy = np.minimum(x.astype(np.int32), _N - 1), np.minimum(y.astype(np.int32), _N - 1)
    fx, fy = x - ix, y - iy
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    i = iy * (_N + 1) + ix
    t00, t01 = _TABLE_PAD.take(i), _TABLE_PAD.take(i + 1)
    t10, t11 = _TABLE_PAD.take(i + _N + 1), _TABLE_PAD.take(i + _N + 2)
    a = t00 + fx * (t01 - t00)
    return a + fy * (t10 + fx * (t11 - t10) - a)


def _fbm(u, v, scales, footprint) -> np.ndarray:
    """Sum of octaves in [-1, 1]; octaves finer than the pixel footprint fade out (no aliasing,
    so consecutive frames see the same texture)."""
    out = np.zeros_like(u)
    for s in scales:
        amp = np.clip(2.0 - 2.0 * footprint / s, 0.0, 1.0)
        out += amp * (value_noise(u, v, s) - 0.5)
    return out * (2.0 / len(scales))


def _hash01(*ints) -> np.ndarray:
    h = np.zeros(np.broadcast(*ints).shape, dtype=np.uint64)
    for k, i in enumerate(ints):
        h ^= (np.asarray(i).astype(np.int64).astype(np.uint64) + np.uint64(0x9E3779B9 + k)) * np.uint64(0x85EBCA6B)
        h ^= h >> np.uint64(15)
    h *= np.uint64(0xC2B2AE35)
    h ^= h >> np.uint64(13)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(0x1000000)


def _band(f: np.ndarray, lo: float, hi: float, width: np.ndarray) -> np.ndarray:
    """Pixel coverage of the interval [lo, hi] for a pixel of footprint `width` centred at f
    (a box-filtered step: analytic anti-aliasing of hard texture edges)."""
    width = np.maximum(width, 1e-4)
    return np.clip((f - lo) / width + 0.5, 0.0, 1.0) * np.clip((hi - f) / width + 0.5, 0.0, 1.0)


def materials(st: Street, hits: Hits, points: np.ndarray, footprint: np.ndarray,
              cond: Condition) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Albedo (N, 3), emission (N, 3) and a wetness mask (N,) of every hit."""
    n = hits.t.size
    alb = np.zeros((n, 3), np.float32)
    emit = np.zeros((n, 3), np.float32)
    x, y, z = points[:, 0] + st.tex_offset[0], points[:, 1], points[:, 2] + st.tex_offset[1]
    mat = hits.mat

    g = np.flatnonzero(mat == ROAD)
    if g.size:
        px, pz, fp = points[g, 0], z[g], footprint[g]
        tex = _fbm(x[g], pz, (0.08, 0.35, 2.5), fp)
        a = 0.11 * (1 + 0.45 * tex)
        centre = _band(px, -0.08, 0.08, fp) * _band(pz % 9.0, 0.0, 3.0, fp)
        line = np.maximum(centre, _band(np.abs(px), 3.93, 4.07, fp))
        a = a + line * (0.6 * (1 + 0.2 * tex) - a)
        alb[g] = a[:, None] * np.array([1.0, 1.0, 1.02])
    for m, base, tile in ((SIDEWALK, 0.32, 1.0), (CURB, 0.42, 0.0)):
        s = np.flatnonzero(mat == m)
        if s.size:
            tex = _fbm(x[s], z[s] + y[s], (0.1, 0.6), footprint[s])
            a = base * (1 + 0.3 * tex)
            if tile:
                joint = (np.minimum(x[s] % tile, z[s] % tile) < 0.03) & (footprint[s] < 0.05)
                a = np.where(joint, a * 0.6, a)
            alb[s] = a[:, None] * np.array([1.0, 0.98, 0.95])
    f = np.flatnonzero(mat == FACADE)
    if f.size:
        _facade_texture(st, hits.idx[f], hits.u[f] + st.tex_offset[1], GROUND_Y - y[f], footprint[f],
                        cond, alb, emit, f)
    c = np.flatnonzero((mat == CAR) | (mat == POLE))
    if c.size:
        _box_texture(st, hits, points, c, footprint[c], cond, alb, emit)
    wet = np.zeros(n, bool)
    if cond.wet:
        wet[(mat == ROAD) | (mat == SIDEWALK)] = True
        alb[wet] *= 0.55            # water darkens rough surfaces
    return alb, emit, wet


def _facade_texture(st, bid, u, h, fp, cond, alb, emit, sel) -> None:
    period = st.win_period[bid]
    col = st.colour[bid]
    tex = _fbm(u, h, (0.12, 0.9), fp)
    a = col * (1 + 0.3 * tex)[:, None]
    cu, floor = np.floor(u / period), np.floor(h / 3.2)
    fu, fh = (u / period) - cu, (h / 3.2) - floor
    wu, wh = fp / period, fp / 3.2
    window = _band(fu, 0.25, 0.75, wu) * _band(fh, 0.3, 0.78, wh) * (h < st.height[bid] - 0.8)
    shop = (floor == 0) * _band(fu, 0.1, 0.9, wu) * _band(fh, 0.15, 0.8, wh)
    glass = np.maximum(window, shop)
    a += glass[:, None] * ((0.06 + 0.03 * tex)[:, None] - a)
    alb[sel] = a
    if cond.window_radiance > 0:
        lit = (glass > 0) & (_hash01(bid, cu, floor) < st.lit_frac[bid])
        glow = cond.window_radiance * (0.5 + _hash01(cu, floor, bid + 7))[lit] * glass[lit]
        emit[sel[lit]] = glow[:, None] * WARM_WINDOW


def _box_texture(st, hits, points, sel, fp, cond, alb, emit) -> None:
    boxes = st.boxes
    i = hits.idx[sel]
    lo, hi = boxes.lo[i], boxes.hi[i]
    rel = (points[sel] - lo) / (hi - lo)                          # 0…1 inside the box
    a = boxes.colour[i]
    car = boxes.kind[i] == CAR
    # paint texture on cars only: poles (and test walls built from POLE boxes) are uniform
    tex = np.where(car, _fbm(points[sel, 0] + points[sel, 2], points[sel, 1], (0.15,), fp), 0.0)
    a = a * (1 + 0.1 * tex)[:, None]
    upper = car & (rel[:, 1] < 0.42) & (rel[:, 2] > 0.15) & (rel[:, 2] < 0.85)   # cabin windows
    a[upper] = 0.05
    wheel = car & (rel[:, 1] > 0.8)
    a[wheel] = 0.03
    alb[sel] = a
    nz = hits.normal[sel, 2]
    rear = car & (nz < -0.5) & (rel[:, 1] > 0.35) & (rel[:, 1] < 0.55) & \
        ((rel[:, 0] < 0.2) | (rel[:, 0] > 0.8)) & boxes.lights[i]
    if cond.lights_on and cond.tail_radiance > 0:
        emit[sel[rear]] = cond.tail_radiance * np.array([1.0, 0.04, 0.02])
    alb[sel[rear]] = [0.4, 0.03, 0.02]


# ----------------------------------------------------------------------------------- lighting
def _sky_radiance(cond: Condition, dirs: np.ndarray) -> np.ndarray:
    elev = np.clip(-dirs[:, 1] / np.linalg.norm(dirs, axis=1), 0, 1)[:, None]
    return np.asarray(cond.sky_horizon) + (np.asarray(cond.sky_zenith) - np.asarray(cond.sky_horizon)) * np.sqrt(elev)


def _in_facade_shadow(st: Street, p: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """Whether the ray from p towards the sun is blocked by the facade on the sun's side."""
    s = 1 if sun[0] > 0 else 0
    xb = (1.0 if s else -1.0) * st.xb[s]
    t = (xb - p[:, 0]) / sun[0]
    y, z = p[:, 1] + t * sun[1], p[:, 2] + t * sun[2]
    edges = st.edges[s]
    k = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, len(edges) - 2)
    bid = st.seg_id[s][k]
    return (t > 0) & ~st.gap[s][k] & (y >= GROUND_Y - st.height[bid]) & (np.abs(p[:, 0]) < st.xb[s] - 0.01)


LAMP_REACH = 40.0   # m; street lamps are windowed (below) to zero at this range


def _lamps(p: np.ndarray, nrm: np.ndarray, lamps: np.ndarray, intensity_rgb: np.ndarray,
           beta: np.ndarray, reach: float = LAMP_REACH) -> np.ndarray:
    """Irradiance (N, 3) from downward-shining street lamps:

        E_c = I_c · profile · cos θ / r² · exp(−β_c r) · window(r)

    with profile = cos(angle from the nadir)^1.5 + 0.05 spill and the usual renderer's window
    (1 − (r/R)⁴)² that takes the last percent of a far lamp's light to zero at R (≥ 0.9 below
    R/1.4), so each pixel only meets the few lamps near it. Points are sorted by z once, so each
    lamp works on one contiguous slice.
    """
    order = np.argsort(p[:, 2])
    ps = np.ascontiguousarray(p[order].T)
    ns = np.ascontiguousarray(nrm[order].T)
    e = np.zeros_like(ps)
    inv_r2max = 1.0 / (reach * reach)
    for lp in lamps.astype(np.float32):
        a, b = np.searchsorted(ps[2], (lp[2] - reach, lp[2] + reach))
        if b <= a:
            continue
        vx, vy, vz = lp[0] - ps[0, a:b], lp[1] - ps[1, a:b], lp[2] - ps[2, a:b]
        r2 = vx * vx + vy * vy + vz * vz
        ir = 1.0 / np.sqrt(r2)
        cos = np.maximum((ns[0, a:b] * vx + ns[1, a:b] * vy + ns[2, a:b] * vz) * ir, 0.0)
        down = np.clip(-vy * ir, 0.0, 1.0)
        q = r2 * inv_r2max
        win = np.maximum(1.0 - q * q, 0.0)
        g = cos * (down * np.sqrt(down) + 0.05) * ir * ir * win * win
        r = r2 * ir
        for c in range(3):
            e[c, a:b] += g * (intensity_rgb[c] * np.exp(-beta[c] * r))
    out = np.empty_like(p)
    out[order] = e.T
    return out


def _active_lamps(st: Street, c2w: np.ndarray) -> np.ndarray:
    cam_z = c2w[2, 3]
    dz = st.lamps[:, 2] - cam_z
    return st.lamps[(dz > -LAMP_REACH) & (dz < 150.0 + LAMP_REACH)]


def irradiance(st: Street, hits: Hits, p: np.ndarray, c2w: np.ndarray, cond: Condition) -> np.ndarray:
    """Irradiance (N, 3) at every surface point from all light sources of the condition."""
    nrm = hits.normal
    e = np.zeros(p.shape, np.float32)
    beta = cond.beta.astype(np.float32)
    if any(cond.sky):
        up = np.clip(-nrm[:, 1], 0, 1)
        e += np.outer(0.5 + 0.5 * up, cond.sky).astype(np.float32)    # walls see half the sky
    if any(cond.ambient):
        e += np.asarray(cond.ambient, np.float32)
    if any(cond.sun):
        cos = np.maximum(nrm @ st.sun_dir.astype(np.float32), 0.0)
        lit = cos * ~_in_facade_shadow(st, p, st.sun_dir)
        e += np.outer(lit, cond.sun).astype(np.float32)
    if cond.lamp_intensity > 0 and len(st.lamps):
        e += _lamps(p, nrm, _active_lamps(st, c2w), (cond.lamp_intensity * SODIUM).astype(np.float32), beta)
    if cond.headlight_intensity > 0:
        _headlights(p, nrm, c2w, cond, e)
    return e


def _headlights(p, nrm, c2w, cond, out) -> None:
    """Add low-beam headlights riding with the camera: point sources with an elliptic spot
    profile exp(−(tx/sx)² − (ty/sy)²) (tx, ty = tangents off the beam axis, sharp cut-off above
    the axis), inverse-square falloff, cos θ and Beer–Lambert extinction on the light path.
    Computed in the camera frame, where the lamps and beams are fixed."""
    rot, pos = c2w[:3, :3].astype(np.float32), c2w[:3, 3].astype(np.float32)
    pc = (p - pos) @ rot                       # points and normals in the camera frame
    ahead = pc[:, 2] > 0.5
    # the beam is cut off ~6° above its axis: skip everything above that early
    sel = np.flatnonzero(ahead & (pc[:, 1] > (cond.headlight_tilt - 0.1) * pc[:, 2]))
    if sel.size == 0:
        return
    pc = np.ascontiguousarray(pc[sel].T)
    nc = np.ascontiguousarray((nrm[sel] @ rot).T)
    sx, sy = cond.headlight_spread
    beta = cond.beta.astype(np.float32)
    inten = (cond.headlight_intensity * HEADLIGHT).astype(np.float32)
    racc = []
    for off in np.asarray(cond.headlight_offsets, np.float32):
        vx, vy, vz = pc[0] - off[0], pc[1] - off[1], pc[2] - off[2]    # light → point
        fwd = vz > 1e-3
        izf = 1.0 / np.where(fwd, vz, 1.0)
        tx, ty = vx * izf, vy * izf - cond.headlight_tilt
        vert = np.where(ty < 0, ty * (1.0 / (0.25 * sy)), ty * (1.0 / sy))
        prof = fwd * np.exp(-(tx * (1.0 / sx)) ** 2 - vert * vert)
        r2 = vx * vx + vy * vy + vz * vz
        ir = 1.0 / np.sqrt(r2)
        cos = np.maximum(-(nc[0] * vx + nc[1] * vy + nc[2] * vz) * ir, 0.0)
        racc.append((prof * cos * ir * ir, r2 * ir))
    e = np.zeros((sel.size, 3), np.float32)
    for g, r in racc:
        for c in range(3):
            e[:, c] += g * (inten[c] * np.exp(-beta[c] * r))
    out[sel] += e


def _wet_reflection(st, hits, p, wet, c2w, cond) -> np.ndarray:
    """Mirror-like reflection on wet ground: Schlick-Fresnel-weighted sky plus glossy lamp lobes."""
    out = np.zeros(p.shape, np.float32)
    w = np.flatnonzero(wet)
    if w.size == 0:
        return out
    d = hits.dirs[w] / np.linalg.norm(hits.dirs[w], axis=1, keepdims=True)
    refl = d.copy()
    refl[:, 1] = -refl[:, 1]                                  # ground normal is ±y
    fresnel = 0.02 + 0.98 * (1 - np.abs(d[:, 1])) ** 5
    out[w] = fresnel[:, None] * _sky_radiance(cond, refl) * 0.7
    if cond.lamp_intensity <= 0:
        return out
    shininess = 60.0
    lamp = (cond.lamp_intensity * SODIUM).astype(np.float32)
    pw = p[w]
    for lp in _active_lamps(st, c2w):
        v = lp.astype(np.float32) - pw
        r = np.sqrt((v * v).sum(1))
        c = (refl * v).sum(1) / r
        k = np.flatnonzero(c > 0.9)                           # 0.9^60 ≈ 2e-3: outside the lobe
        if k.size == 0:
            continue
        lobe = np.exp(shininess * np.log(c[k])) * (shininess + 2) / (2 * np.pi)
        out[w[k]] += ((fresnel[k] * lobe) / r[k] ** 2)[:, None] * lamp * np.exp(-r[k, None] * cond.beta.astype(np.float32))
    return out


def shade(st: Street, hits: Hits, c2w: np.ndarray, K: np.ndarray, cond: Condition) -> np.ndarray:
    """Noise-free linear radiance (H, W, 3) reaching the camera, before glare and sensor."""
    p = hits.points.astype(np.float32)
    ray_len = np.linalg.norm(hits.dirs, axis=1)
    dist = np.where(np.isfinite(hits.t), hits.t, 0.0) * ray_len
    # pixel footprint on the surface (m), grown at grazing incidence
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, hits.dirs)) / ray_len
    footprint = dist / K[0, 0] / np.maximum(cos_inc, 0.05)
    alb, emit, wet = materials(st, hits, p, footprint, cond)
    surf = alb / np.pi * irradiance(st, hits, p, c2w, cond) + emit
    if cond.wet:
        surf += _wet_reflection(st, hits, p, wet, c2w, cond)
    trans = np.exp(-np.outer(dist, cond.beta).astype(np.float32))
    out = surf * trans + np.asarray(cond.airlight) * (1 - trans)
    sky = hits.mat == SKY
    if sky.any():
        # infinitely far: the sky seen through fog is pure airlight
        clear = np.exp(-cond.beta_fog * 3000.0)
        out[sky] = _sky_radiance(cond, hits.dirs[sky]) * clear + np.asarray(cond.airlight) * (1 - clear)
    return out.reshape(hits.height, hits.width, 3)


def point_emitters(st: Street, c2w: np.ndarray, cond: Condition) -> tuple[np.ndarray, np.ndarray]:
    """World positions (E, 3) and radiant intensities (E, 3) of lamp heads and tail lights."""
    pos, inten = [], []
    if cond.lamp_intensity > 0 and len(st.lamps):
        # the luminaire's own glow towards the camera (its bulb and diffuser)
        pos.append(st.lamps + np.array([0, 0.05, 0]))
        inten.append(np.tile(cond.lamp_intensity * 0.02 * SODIUM, (len(st.lamps), 1)))
    if cond.lights_on and cond.tail_radiance > 0:
        b = st.boxes
        cars = np.flatnonzero(b.lights & (b.kind == CAR))
        if cars.size:
            lo, hi = b.lo[cars], b.hi[cars]
            yy = lo[:, 1] + 0.45 * (hi[:, 1] - lo[:, 1])
            for fx in (0.1, 0.9):
                xx = lo[:, 0] + fx * (hi[:, 0] - lo[:, 0])
                pos.append(np.stack([xx, yy, lo[:, 2] - 0.01], 1))
                # the lit lens area (≈0.35 × 0.2 m) times its radiance
                inten.append(np.tile(cond.tail_radiance * 0.07 * np.array([1.0, 0.04, 0.02]), (cars.size, 1)))
    if not pos:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pos), np.concatenate(inten)


def splat_emitters(image: np.ndarray, depth: np.ndarray, st: Street, c2w: np.ndarray, K: np.ndarray,
                   cond: Condition) -> np.ndarray:
    """Add unresolved point emitters: radiance I·exp(−βd)/d² spread over one pixel's solid angle,
    bilinearly splatted, hidden where the depth map shows something closer."""
    pos, inten = point_emitters(st, c2w, cond)
    return splat_points(image, depth, pos, inten, c2w, K, cond)


def splat_points(image: np.ndarray, depth: np.ndarray, pos: np.ndarray, inten: np.ndarray,
                 c2w: np.ndarray, K: np.ndarray, cond: Condition) -> np.ndarray:
    """Splat point emitters at world positions ``pos`` (E, 3) with radiant intensities ``inten``
    (E, 3) into ``image`` (see splat_emitters)."""
    if len(pos) == 0:
        return image
    h, w = depth.shape
    w2c = np.linalg.inv(c2w)
    cam = pos @ w2c[:3, :3].T + w2c[:3, 3]
    ok = cam[:, 2] > 0.5
    cam, inten = cam[ok], inten[ok]
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2] - 0.5
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2] - 0.5
    dist = np.linalg.norm(cam, axis=1)
    pixel_sr = 1.0 / (K[0, 0] * K[1, 1])
    rad = inten * np.exp(-np.outer(dist, cond.beta)) / dist[:, None] ** 2 / pixel_sr
    out = image.copy()
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            wgt = (1 - np.abs(u - uu)) * (1 - np.abs(v - vv))
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            uu, vv, wgt, r, z = uu[inside], vv[inside], wgt[inside], rad[inside], cam[inside, 2]
            d = depth[vv, uu]
            seen = (d == 0) | (d > z - 0.3)
            np.add.at(out, (vv[seen], uu[seen]), r[seen] * wgt[seen, None])
    return out


def glare(image: np.ndarray, cond: Condition) -> np.ndarray:
    """Linear glare PSF: (1 − Σw)·δ + Σ w·Gaussian(σ); σ scales with the image width."""
    scale = image.shape[1] / 320.0
    total = sum(wt for _, wt in cond.glare)
    out = image * (1 - total)
    img = image.astype(np.float32)
    for sigma, wt in cond.glare:
        out += wt * cv2.GaussianBlur(img, (0, 0), sigma * scale, borderType=cv2.BORDER_REFLECT)
    return out


def rain_streaks(image: np.ndarray, cond: Condition, rng: np.random.Generator) -> np.ndarray:
    """Motion-blurred drops between camera and scene: they scatter the local light (brighter than
    the background where it is dark, near lamps brighter still)."""
    if cond.rain <= 0:
        return image
    h, w = image.shape[:2]
    n = int(cond.rain * h * w / 90)
    drops = np.zeros((h, w), np.float32)
    drops[rng.integers(0, h, n), rng.integers(0, w, n)] = rng.uniform(0.3, 1.0, n)
    length = max(3, int(h / 8))
    kernel = np.zeros((length, length), np.float32)
    slant = rng.uniform(-0.25, 0.25)
    for k in range(length):
        kernel[k, int(round((length - 1) / 2 + slant * (k - (length - 1) / 2)))] = 1.0
    streak = cv2.filter2D(drops, -1, kernel / length * 2.5)
    streak = np.clip(streak, 0, 0.6)[..., None]
    env = cv2.GaussianBlur(image.astype(np.float32), (0, 0), max(2.0, w / 40))
    light = 1.4 * env + 0.15 * np.asarray(cond.airlight, np.float32) + 0.02 / (1.0 / cond.exposure)
    return image * (1 - streak) + streak * light


def sensor(radiance: np.ndarray, cond: Condition, rng: np.random.Generator | None) -> np.ndarray:
    """Radiance → 8-bit-quantised gamma-encoded RGB in [0, 1]. rng=None gives the noise-free image.

    Electrons e_c = clip(L_c / exposure, 0, 1) · full_well · qe_c; Poisson shot noise (Gaussian
    approximation) and read noise are added, white balance divides by qe_c (so the channel with
    the lowest efficiency — blue — is amplified most), then gamma and quantisation.
    """
    qe = np.asarray(cond.qe, np.float32)
    signal = np.clip(radiance / cond.exposure, 0.0, 1.0) * (cond.full_well * qe)
    if rng is not None:
        noise = rng.standard_normal(radiance.shape, dtype=np.float32)
        signal = signal + noise * np.sqrt(signal + cond.read_noise ** 2)
    v = np.clip(signal / (cond.full_well * qe), 0.0, 1.0)
    v = v ** (1.0 / cond.gamma)
    return (np.round(v * 255.0) / 255.0).astype(np.float32)
