"""Procedural colour (albedo x Lambertian sun + ambient, optionally plus specular reflection) and LiDAR
reflectivity.

Textures combine what a neural field learns easily (per-object base colours, smooth low-frequency variation,
shading by a fixed sun, cast shadows) with high-contrast corners SIFT can match (windows, doors, shop signs,
checker posters, traffic signs, dashed lane markings, zebra crossings, paving joints). Without specular shading
nothing depends on the viewing direction except the sky, which depends on the direction only.

Specular shading (`realism.specular`) makes car paint and glass (car windows, facade and shop windows) view
dependent. A hit seen along unit direction d with normal n (turned towards the viewer, cos = -d.n) gets

    rgb = diffuse (1 - w F) + w F sky(d + 2 cos n) + s (n.h)^p sun_colour,   F = F0 + (1 - F0) (1 - cos)^5

(Schlick's Fresnel term; h the half vector between the sun and the viewer, Blinn-Phong; the highlight needs a lit
surface facing the sun). The environment reflected is the sky model alone (no inter-reflections, no occlusion).
Per material (F0, mirror weight w, highlight strength s, exponent p): clear-coat paint (0.04, 0.6, 0.8, 120), a
refractive index of about 1.5, with the mirror image softened by orange peel and metallic flakes; glass (0.06,
1.0, 2.5, 600), n = 1.5 for a single face (0.04) plus the weaker second faces of laminated or double glazing. So
glass reflects 6 % of the sky head on and most of it at grazing angles; sun glints saturate, as they do in real
cameras. The diffuse part is unchanged: with the switch off, every colour is exactly the view-independent one.
"""
from __future__ import annotations

import numpy as np

from . import world as W
from .road import LANE_WIDTH, ROAD_HALF_WIDTH

SKY_HORIZON = np.array([0.80, 0.86, 0.93])
SKY_ZENITH = np.array([0.30, 0.50, 0.84])
SKY_BELOW = np.array([0.62, 0.64, 0.66])
AMBIENT = 0.5
SUN = 0.55

# specular materials (module docstring): Schlick F0, mirror weight, highlight strength, Blinn-Phong exponent
MATTE, PAINT, GLASS = 0, 1, 2
SPECULAR_MATERIALS = np.array([[0.0, 0.0, 0.0, 1.0], [0.04, 0.6, 0.8, 120.0], [0.06, 1.0, 2.5, 600.0]], np.float32)
SUN_COLOUR = np.array([1.0, 0.97, 0.90], np.float32)


def sun_direction(theta0: float) -> np.ndarray:
    """Unit vector towards the sun: 55 deg elevation, 40 deg left of the street's initial heading."""
    el, az = np.radians(55.0), theta0 + np.radians(40.0)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


# --- deterministic helpers -------------------------------------------------------------------------------------
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def hash01(*keys) -> np.ndarray:
    """Uniform [0, 1) from integer keys (floats are floored), broadcast over arrays; splitmix64 mixing."""
    arrays = []
    for k in keys:
        a = np.atleast_1d(np.asarray(k))
        arrays.append(np.floor(a).astype(np.int64) if a.dtype.kind == "f" else a.astype(np.int64))
    arrays = np.broadcast_arrays(*arrays)
    h = np.full(arrays[0].shape, _GOLDEN, np.uint64)
    with np.errstate(over="ignore"):
        for a in arrays:
            x = (h ^ a.astype(np.uint64)) + _GOLDEN
            x = (x ^ (x >> np.uint64(30))) * _M1
            x = (x ^ (x >> np.uint64(27))) * _M2
            h = x ^ (x >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


class Noise:
    """Smooth band-limited noise in [-1, 1]-ish: a sum of random plane waves (cheap and C-infinity), float32."""

    def __init__(self, rng: np.random.Generator, components: int = 5):
        d = rng.normal(size=(components, 3))
        self.dirs = np.ascontiguousarray((d / np.linalg.norm(d, axis=1, keepdims=True)).T, np.float32)  # (3, K)
        self.freq = rng.uniform(0.7, 1.3, components).astype(np.float32)
        self.phase = rng.uniform(0, 2 * np.pi, components).astype(np.float32)
        self.weights = np.full(components, np.sqrt(2.0 / components), np.float32)
        self._scaled: dict[float, np.ndarray] = {}

    def __call__(self, P: np.ndarray, scale: float) -> np.ndarray:
        D = self._scaled.get(scale)
        if D is None:
            D = self._scaled[scale] = np.ascontiguousarray(self.dirs * (2 * np.pi * self.freq / np.float32(scale)))
        arg = mm(np.asarray(P, np.float32), D)
        arg += self.phase
        return mm(np.sin(arg, out=arg), self.weights)


def mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`a @ b` for tall `a` (N, k) and a small `b` (k, m) or (k,), without BLAS: OpenBLAS threads every large
    product and its spinning threads then compete with open3d's (measured: 40 % of the CPU time here)."""
    return np.einsum("ij,jk->ik" if b.ndim == 2 else "ij,j->i", a, b)


def _rect(x, y, x0, x1, y0, y1):
    return (x > x0) & (x < x1) & (y > y0) & (y < y1)


def _frac(x):
    return x - np.floor(x)


def C(*v) -> np.ndarray:
    return np.array(v, np.float32)


def _put(rgb: np.ndarray, mask: np.ndarray, colour: np.ndarray) -> None:
    """rgb[mask] = colour (a constant (3,) or per-row (N, 3) colour)."""
    rgb[mask] = colour if colour.ndim == 1 else colour[mask]


POSTER_PALETTE = np.array([[0.05, 0.05, 0.05], [0.95, 0.95, 0.92], [0.85, 0.12, 0.10], [0.98, 0.80, 0.10],
                           [0.10, 0.35, 0.80]], np.float32)
BAND_PALETTE = np.array([[0.75, 0.10, 0.10], [0.10, 0.25, 0.60], [0.12, 0.45, 0.20], [0.10, 0.10, 0.10],
                         [0.85, 0.55, 0.10], [0.55, 0.15, 0.45]], np.float32)


def _facade_windows(rgb: np.ndarray, refl: np.ndarray, material: np.ndarray, p: np.ndarray, u: np.ndarray,
                    v: np.ndarray, cap: np.ndarray) -> None:
    """Upper floors of a facade, in place: a window grid, each window (glass) with its own look."""
    seed, height, ground = p[:, W.F_SEED], p[:, W.F_HEIGHT], p[:, W.F_GROUND_H]
    up = np.flatnonzero((v > ground) & (v < height - 0.7) & ~cap & (u > 0.4))
    if not len(up):
        return
    q, uu, vv, sd = p[up], u[up], v[up] - ground[up], seed[up]
    fh, ww, wh = q[:, W.F_FLOOR_H], q[:, W.F_WIN_W], q[:, W.F_WIN_H]
    sp, sill = q[:, W.F_SPACING], q[:, W.F_SILL]
    f = np.floor(vv / fh)
    fy = vv - f * fh
    col = np.floor(uu / sp)
    fx = uu - col * sp - (sp - ww) / 2
    frame_box = _rect(fx, fy, -0.1, ww + 0.1, sill - 0.12, sill + wh + 0.1)
    win = _rect(fx, fy, 0, ww, sill, sill + wh)
    style = q[:, W.F_STYLE]
    sub = rgb[up]
    ledge = (style == 2) & (np.abs(fy) < 0.12)
    sub[ledge] *= 0.78
    _put(sub, frame_box & ~win, q[:, W.F_FRAME])
    w = np.flatnonzero(win)
    if len(w):
        cw, fw, sw = col[w], f[w], sd[w]
        hw = hash01(cw, fw, sw)
        rel = (fy[w] - sill[w]) / np.maximum(wh[w], 1e-6)
        wcol = C(0.15, 0.18, 0.24) + (0.12 * rel)[:, None]
        wcol[hw < 0.12] = C(0.88, 0.78, 0.48)  # lit
        curtain = (hw > 0.12) & (hw < 0.4) & (rel > 0.45 + 0.3 * hash01(cw, fw, sw + 2))
        shade = 0.8 + 0.4 * hash01(cw[curtain], fw[curtain], sw[curtain] + 1)
        wcol[curtain] = C(0.72, 0.66, 0.56) * shade[:, None]
        mullion = (style[w] == 1) & (np.abs(fx[w] - ww[w] / 2) < 0.035)
        wcol[mullion] = q[w][mullion][:, W.F_FRAME]
        sub[w] = wcol
        r = refl[up]
        r[w] = 0.08
        refl[up] = r
        glass = material[up]
        glass[w[~mullion]] = GLASS
        material[up] = glass
    rgb[up] = sub


def _facade_ground_floor(rgb: np.ndarray, refl: np.ndarray, material: np.ndarray, p: np.ndarray, u: np.ndarray,
                         v: np.ndarray, cap: np.ndarray) -> None:
    """Ground floor of a facade, in place: modules with shop windows (glass) and sign bands, doors or posters."""
    seed, ground = p[:, W.F_SEED], p[:, W.F_GROUND_H]
    gfl = np.flatnonzero((v < ground) & ~cap)
    if not len(gfl):
        return
    q, uu, vv, sd, gh = p[gfl], u[gfl], v[gfl], seed[gfl], ground[gfl]
    mw = q[:, W.F_MODULE_W]
    m = np.floor(uu / mw)
    fm = uu - m * mw
    hm = hash01(m, sd, 7)
    sub = rgb[gfl]
    sub[vv < 0.35] *= 0.72  # plinth
    shop = hm < 0.55
    band = shop & (vv > gh - 0.75) & (vv < gh - 0.15) & (fm > 0.15) & (fm < mw - 0.15)
    door_x = 0.3 + (mw - 1.6) * hash01(m, sd, 9)
    door = (hm < 0.75) & _rect(fm, vv, door_x, door_x + 1.05, 0.0, 2.25)
    window = shop & _rect(fm, vv, 0.3, mw - 0.3, 0.55, gh - 1.0) & ~door
    px0 = 0.4 + (mw - 1.4) * hash01(m, sd, 10)
    poster = (hm >= 0.75) & (hm < 0.95) & _rect(fm, vv, px0, px0 + 0.9, 0.8, 2.0)
    r = refl[gfl]
    i = np.flatnonzero(band)
    if len(i):
        sub[i] = BAND_PALETTE[(hash01(m[i], sd[i], 8) * len(BAND_PALETTE)).astype(int)]
        letter = (hash01(np.floor(fm[i] / 0.32), m[i], sd[i]) > 0.45) & (vv[i] > gh[i] - 0.62) \
            & (vv[i] < gh[i] - 0.28) & (fm[i] > 0.4) & (fm[i] < mw[i] - 0.4) & (_frac(fm[i] / 0.32) < 0.7)
        sub[i[letter]] = C(0.95, 0.95, 0.9)
        r[i[letter]] = 0.6
    i = np.flatnonzero(window)
    if len(i):
        sub[i] = C(0.12, 0.14, 0.17) + (0.25 * hash01(np.floor(fm[i] / 0.9), m[i], sd[i] + 3))[:, None] \
            * C(0.9, 0.8, 0.6)
        r[i] = 0.08
        glass = material[gfl]
        glass[i] = GLASS
        material[gfl] = glass
    i = np.flatnonzero(door)
    if len(i):
        sub[i] = C(0.28, 0.18, 0.10) * (0.7 + 0.6 * hash01(m[i], sd[i], 12))[:, None]
    i = np.flatnonzero(poster)
    if len(i):
        pc = hash01(np.floor((fm[i] - px0[i]) / 0.18), np.floor((vv[i] - 0.8) / 0.2), m[i] + sd[i])
        sub[i] = POSTER_PALETTE[(pc * len(POSTER_PALETTE)).astype(int)]
        r[i] = 0.6
    rgb[gfl] = sub
    refl[gfl] = r


class Shader:
    """Colour and reflectivity of hit points, given the object table and the street layout (float32 throughout)."""

    def __init__(self, rng: np.random.Generator, kinds: np.ndarray, colours: np.ndarray, params: np.ndarray,
                 crosswalks: np.ndarray, theta0: float, specular: bool = False):
        self.kinds = np.asarray(kinds, np.int64)
        self.colours = np.asarray(colours, np.float32)
        self.params = np.asarray(params, np.float32)
        self.crosswalks = np.asarray(crosswalks, np.float64)
        self.noise = Noise(rng)
        self.noise2 = Noise(rng)
        self.sun = sun_direction(theta0)
        self._sun32 = self.sun.astype(np.float32)
        self.dash_offset = float(rng.uniform(0, 9.0))
        self.road_seed = int(rng.integers(1, 2**20))
        self.specular = bool(specular)

    def extend(self, kinds: np.ndarray, colours: np.ndarray, params: np.ndarray) -> Shader:
        """The same shader over a longer object table (static + moving objects)."""
        s = object.__new__(Shader)
        s.__dict__.update(self.__dict__)
        s.kinds, s.colours, s.params = np.asarray(kinds), np.asarray(colours, np.float32), \
            np.asarray(params, np.float32)
        return s

    # --- sky
    @staticmethod
    def sky(directions: np.ndarray) -> np.ndarray:
        """Colour of rays that hit nothing: a smooth gradient in elevation (direction only)."""
        d = np.asarray(directions, np.float32)
        e = d[:, 2:3] / np.linalg.norm(d, axis=1, keepdims=True)
        t = np.clip(e / np.float32(0.7), 0.0, 1.0) ** np.float32(0.6)
        above = SKY_HORIZON.astype(np.float32) * (1 - t) + SKY_ZENITH.astype(np.float32) * t
        b = np.clip(1 + e / np.float32(0.05), 0, 1)
        below = SKY_HORIZON.astype(np.float32) * b + SKY_BELOW.astype(np.float32) * (1 - b)
        return np.where(e >= 0, above, below)

    # --- surfaces
    def albedo(self, obj: np.ndarray, local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) albedo and (N,) LiDAR reflectivity of hits on objects `obj` at local/world coordinates."""
        rgb, refl, _ = self.materials(obj, local, world)
        return rgb, refl

    def materials(self, obj: np.ndarray, local: np.ndarray,
                  world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`albedo` and the (N,) uint8 specular material of every hit (`MATTE`, `PAINT` or `GLASS`)."""
        n = len(obj)
        rgb = np.empty((n, 3), np.float32)
        refl = np.empty(n, np.float32)
        material = np.zeros(n, np.uint8)
        kind = self.kinds[obj]
        order = np.argsort(kind, kind="stable")
        bounds = np.searchsorted(kind[order], np.arange(len(KINDS) + 1))
        for k, fn in enumerate(self._functions()):
            rows = order[bounds[k]:bounds[k + 1]]
            if len(rows):
                out = fn(obj[rows], local[rows], world[rows])  # (rgb, refl) or (rgb, refl, material)
                rgb[rows], refl[rows] = out[0], out[1]
                if len(out) > 2:
                    material[rows] = out[2]
        return rgb, refl, material

    def _functions(self):
        return [getattr(self, "_" + name) for name in KINDS]

    def shade(self, albedo: np.ndarray, normals: np.ndarray, lit: np.ndarray, directions: np.ndarray | None = None,
              material: np.ndarray | None = None) -> np.ndarray:
        """Lambertian: albedo * (ambient + sun * max(0, n . sun) * lit); normals face the viewer's side. With
        `specular` on, the view `directions` (N, 3) and `material` add reflections (module docstring)."""
        cos = np.clip(mm(normals, self._sun32), 0.0, None)
        diffuse = albedo * (np.float32(AMBIENT) + np.float32(SUN) * cos * lit)[:, None]
        if not self.specular or directions is None or material is None:
            return diffuse
        return self._with_specular(diffuse, normals, lit, directions, material)

    def _with_specular(self, diffuse: np.ndarray, normals: np.ndarray, lit: np.ndarray, directions: np.ndarray,
                       material: np.ndarray) -> np.ndarray:
        """`diffuse` with the sky's Fresnel-weighted mirror image and the sun's highlight on glossy rows."""
        rows = np.flatnonzero(material)
        if not len(rows):
            return diffuse
        f0, weight, strength, exponent = SPECULAR_MATERIALS[material[rows]].T
        n = np.asarray(normals[rows], np.float32)
        d = np.asarray(directions[rows], np.float32)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        cos_view = np.clip(-np.einsum("ij,ij->i", n, d), 0.0, 1.0)
        mirror = weight * (f0 + (1 - f0) * (1 - cos_view) ** 5)
        reflected = d + (2 * cos_view)[:, None] * n
        half = self._sun32 - d
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), np.float32(1e-6))
        sunward = (mm(n, self._sun32) > 0) * np.asarray(lit[rows], np.float32)
        highlight = strength * np.clip(np.einsum("ij,ij->i", n, half), 0.0, 1.0) ** exponent * sunward
        out = np.array(diffuse, np.float32)
        out[rows] = out[rows] * (1 - mirror)[:, None] + mirror[:, None] * self.sky(reflected) \
            + highlight[:, None] * SUN_COLOUR
        return out

    def _curb(self, obj, L, P):
        c = self.colours[obj] * (1 + 0.06 * self.noise(P, 4.0))[:, None]
        return c, np.full(len(obj), 0.3, np.float32)

    def _road(self, obj, L, P):
        s, y = L[:, 0], L[:, 1]
        g = 0.32 + 0.045 * self.noise(P, 7.0) + 0.02 * self.noise2(P, 1.6)
        # repaired patches: rectangles in 5 m x 2.5 m cells
        ci, cj = np.floor(s / 5.0), np.floor((y + 20.0) / 2.5)
        h = hash01(ci, cj, self.road_seed)
        cand = np.flatnonzero(h < 0.18)
        if len(cand):
            a, b = ci[cand], cj[cand]
            fs, fy = s[cand] - a * 5.0, (y[cand] + 20.0) - b * 2.5
            a0 = 0.3 + 2.0 * hash01(a, b, 1)
            patch = _rect(fs, fy, a0, a0 + 1.2 + 1.2 * hash01(a, b, 3), 0.3, 2.2 - 0.6 * hash01(a, b, 4))
            g[cand[patch]] *= 0.75
        rgb = g[:, None] * C(1.0, 1.0, 1.03)
        ay = np.abs(y)
        mark = (ay < 0.07) & (_frac((s + self.dash_offset) / 9.0) < 1 / 3)  # dashed centre line
        mark |= np.abs(ay - LANE_WIDTH) < 0.07  # edge lines
        mark |= (ay > LANE_WIDTH) & (ay < ROAD_HALF_WIDTH - 0.15) & (_frac(s / 6.5) * 6.5 < 0.12)  # parking bays
        for c in self.crosswalks:
            near = np.abs(s - c) < 2.7
            if near.any():
                zebra = (np.abs(s - c) < 1.6) & (ay < LANE_WIDTH - 0.3) & (_frac((y + 20.0) / 1.1) < 0.5)
                zebra |= (np.abs(s - c + 2.4) < 0.18) & (y < 0) & (ay < LANE_WIDTH - 0.1)  # stop lines
                zebra |= (np.abs(s - c - 2.4) < 0.18) & (y > 0) & (ay < LANE_WIDTH - 0.1)
                mark |= zebra
        m = np.flatnonzero(mark)
        rgb[m] = (0.86 + 0.05 * self.noise2(P[m], 2.0))[:, None] * C(1.0, 1.0, 0.97)
        refl = np.full(len(obj), 0.08, np.float32)
        refl[m] = 0.75
        return rgb, refl

    def _sidewalk(self, obj, L, P):
        s, y = L[:, 0], L[:, 1] + 20.0
        t = 0.6
        i, j = np.floor(s / t), np.floor(y / t)
        g = 0.58 + 0.04 * self.noise(P, 5.0) + 0.05 * (hash01(i, j, 11) - 0.5)
        fs, fy = s - i * t, y - j * t
        joint = (np.minimum(fs, t - fs) < 0.02) | (np.minimum(fy, t - fy) < 0.02)
        g[joint] *= 0.72
        return g[:, None].astype(np.float32) * C(1.0, 0.97, 0.92), np.full(len(obj), 0.25, np.float32)

    def _facade(self, obj, L, P):
        """Facade: a noisy base colour with grime and a cornice, then its window grid and its ground floor."""
        p = self.params[obj]
        base = self.colours[obj]
        u, v, cap = L[:, 0], L[:, 1], L[:, 2] > 0.5
        rgb = base * (1 + 0.10 * self.noise(P, 8.0) + 0.04 * self.noise2(P, 2.5))[:, None]
        rgb *= (0.82 + 0.18 * np.clip(v / 2.5, 0, 1))[:, None]  # grime near the ground
        refl = np.full(len(obj), 0.3, np.float32)
        material = np.zeros(len(obj), np.uint8)
        cornice = (v > p[:, W.F_HEIGHT] - 0.5) & ~cap
        rgb[cornice] = base[cornice] * 0.62
        _facade_windows(rgb, refl, material, p, u, v, cap)
        _facade_ground_floor(rgb, refl, material, p, u, v, cap)
        return rgb, refl, material

    def _pole(self, obj, L, P):
        c = self.colours[obj] * (0.9 + 0.1 * np.clip(L[:, 2] / 3.0, 0, 1))[:, None]
        band = np.abs(L[:, 2] - 1.0) < 0.15  # a reflective band
        c[band] = C(0.9, 0.9, 0.9)
        return c, np.where(band, 0.9, 0.35).astype(np.float32)

    def _sign(self, obj, L, P):
        p = self.params[obj]
        kind, half = p[:, W.S_TYPE].astype(int), p[:, W.S_HALF]
        x, z = L[:, 0] / half, L[:, 2] / half  # [-1, 1] on the face
        out = self.colours[obj].copy()
        white, grey, black = C(0.95, 0.95, 0.95), C(0.55, 0.55, 0.56), C(0.05, 0.05, 0.05)
        ax, az = np.abs(x), np.abs(z)
        r = np.hypot(x, z)
        d = ax + az
        # 0: blue square, white border and a white T
        k = kind == 0
        tee = ((ax < 0.14) & (z < 0.45)) | ((np.abs(z - 0.45) < 0.14) & (ax < 0.6))
        out[k & ((np.maximum(ax, az) > 0.85) | tee)] = white
        # 1: red ring, white disc, grey corners
        k = kind == 1
        out[k & (r <= 0.7)] = white
        out[k & (r > 0.95)] = grey
        # 2: yellow diamond with black border
        k = kind == 2
        out[k & (d > 0.82)] = black
        out[k & (d > 0.98)] = grey
        # 3: 4 x 4 checker
        k = kind == 3
        chk = (np.floor((x + 1) * 2) + np.floor((z + 1) * 2)) % 2 == 0
        out[k & chk] = black
        out[k & ~chk] = white
        return out, np.full(len(obj), 0.95, np.float32)

    def _car(self, obj, L, P):
        p = self.params[obj]
        x, y, z = L[:, 0], L[:, 1], L[:, 2]
        length, width, height = p[:, W.C_LENGTH], p[:, W.C_WIDTH], p[:, W.C_HEIGHT]
        top, cx0, cx1 = p[:, W.C_BODY_TOP], p[:, W.C_CABIN_X0], p[:, W.C_CABIN_X1]
        body = self.colours[obj] * (1 + 0.03 * self.noise2(P, 2.0))[:, None]
        rgb = body.copy()
        refl = np.full(len(obj), 0.5, np.float32)
        bottom = -height / 2
        trim = z < bottom + 0.4
        rgb[trim] = body[trim] * 0.35 + 0.03
        mid = (cx0 + cx1) / 2
        pillar = ((np.abs(x - cx0) < 0.12) | (np.abs(x - cx1) < 0.1) | (np.abs(x - mid) < 0.06)) \
            & (np.abs(y) > width / 2 - 0.12)
        glass = (z > top + 0.04) & (z < height / 2 - 0.07) & ~pillar
        rgb[glass] = C(0.07, 0.09, 0.12) + (0.15 * (z[glass] - top[glass]) / 0.6)[:, None]
        front, rear = x > length / 2 - 0.02, x < -length / 2 + 0.02
        lamp = (z > top - 0.28) & (z < top - 0.1) & (np.abs(y) > width / 2 - 0.38)
        rgb[front & lamp] = C(0.95, 0.95, 0.85)
        rgb[rear & lamp] = C(0.75, 0.05, 0.04)
        plate = (front | rear) & (np.abs(y) < 0.26) & (z > bottom + 0.38) & (z < bottom + 0.5)
        rgb[plate] = C(0.92, 0.92, 0.9)
        refl[glass] = 0.1
        refl[plate] = 0.95
        material = np.where(glass, GLASS, np.where(trim | plate, MATTE, PAINT)).astype(np.uint8)
        return rgb, refl, material

    def _tyre(self, obj, L, P):
        r = np.hypot(L[:, 0], L[:, 1])
        half = self.params[obj][:, 1]
        hub = (r < 0.19) & (np.abs(np.abs(L[:, 2]) - half) < 1e-3)
        c = self.colours[obj].copy()
        c[hub] = C(0.6, 0.6, 0.62)
        return c, np.full(len(obj), 0.1, np.float32)

    def _trunk(self, obj, L, P):
        ang = np.arctan2(L[:, 1], L[:, 0])
        c = self.colours[obj] * (1 + 0.12 * np.sin(7 * ang + 2 * L[:, 2]))[:, None]
        return c, np.full(len(obj), 0.2, np.float32)

    def _person(self, obj, L, P):
        """Clothes with soft folds (in the person's own frame, so they move along); a head with hair on top and
        at the back (its local frame is centred on the head, x forward)."""
        p = self.params[obj]
        rgb = self.colours[obj] * (1 + 0.06 * self.noise2(L, 0.4))[:, None]
        refl = np.full(len(obj), 0.3, np.float32)
        head = p[:, W.P_PART] == W.PART_HEAD
        r = p[:, W.P_RADIUS]
        hair = head & ((L[:, 2] > 0.25 * r) | ((L[:, 0] < -0.2 * r) & (L[:, 2] > -0.45 * r)))
        rgb[hair] = p[hair][:, W.P_HAIR]
        refl[head] = 0.35
        refl[hair] = 0.1
        return rgb, refl

    def _crown(self, obj, L, P):
        c = self.colours[obj] * (0.85 + 0.22 * self.noise(L, 1.6) + 0.12 * self.noise2(L, 0.6))[:, None]
        return np.clip(c, 0, 1), np.full(len(obj), 0.25, np.float32)


KINDS = W.KIND_NAMES
