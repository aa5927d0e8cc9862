"""Procedural street geometry: road, kerbs, sidewalks, facades, poles with signs, trees, parked cars, and the meshes
of cars and pedestrians.

Everything is one triangle soup (`Geometry`) with, per vertex, a *local* coordinate (road: arc length and lateral
offset; facades: distance along the building and height; cars, signs, wheels, crowns: the object's own frame) and,
per triangle, an object id. Interpolating the local coordinate with the ray hit's barycentrics gives exact texture
coordinates on planar triangles, so `shading.py` computes colours from (kind, object parameters, local, world).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from drivepose.geometry import se3

from .road import CURB_HEIGHT, FACADE_OFFSET, LANE_WIDTH, PARKING_WIDTH, ROAD_HALF_WIDTH, Road

# object kinds
ROAD, SIDEWALK, CURB, FACADE, POLE, SIGN, CAR, TYRE, TRUNK, CROWN, PERSON = range(11)
KIND_NAMES = ("road", "sidewalk", "curb", "facade", "pole", "sign", "car", "tyre", "trunk", "crown", "person")
N_PARAMS = 16

# facade parameter slots
F_FLOOR_H, F_WIN_W, F_WIN_H, F_SPACING, F_GROUND_H, F_HEIGHT, F_SILL, F_MODULE_W, F_STYLE, F_SEED = range(10)
F_FRAME = slice(10, 13)
F_BAND = slice(13, 16)
# car parameter slots
C_LENGTH, C_WIDTH, C_HEIGHT, C_BODY_TOP, C_CABIN_X0, C_CABIN_X1 = range(6)
# sign parameter slots
S_TYPE, S_HALF = range(2)
# person parameter slots: which part (clothing or head), the head's radius and its hair colour
P_PART, P_RADIUS = range(2)
P_HAIR = slice(2, 5)
PART_CLOTHING, PART_HEAD = 0, 1

CAR_PALETTE = np.array([[0.85, 0.85, 0.83], [0.08, 0.08, 0.09], [0.55, 0.57, 0.60], [0.65, 0.08, 0.07],
                        [0.10, 0.22, 0.55], [0.12, 0.30, 0.18], [0.80, 0.62, 0.12], [0.35, 0.20, 0.12]])
FACADE_PALETTE = np.array([[0.78, 0.70, 0.58], [0.70, 0.45, 0.35], [0.85, 0.82, 0.74], [0.55, 0.60, 0.66],
                           [0.80, 0.66, 0.45], [0.62, 0.66, 0.55], [0.72, 0.55, 0.55], [0.90, 0.86, 0.70],
                           [0.50, 0.42, 0.38], [0.66, 0.72, 0.78]])
# street clothing is mostly dark or muted, with a few bright tops
SHIRT_PALETTE = np.array([[0.06, 0.06, 0.07], [0.10, 0.13, 0.25], [0.40, 0.41, 0.43], [0.85, 0.85, 0.82],
                          [0.62, 0.10, 0.10], [0.66, 0.58, 0.44], [0.18, 0.32, 0.20], [0.20, 0.40, 0.65],
                          [0.85, 0.60, 0.15]])
TROUSER_PALETTE = np.array([[0.12, 0.17, 0.30], [0.07, 0.07, 0.08], [0.30, 0.30, 0.32], [0.55, 0.48, 0.36],
                            [0.22, 0.30, 0.45]])
SKIN_PALETTE = np.array([[0.92, 0.74, 0.62], [0.80, 0.60, 0.46], [0.62, 0.44, 0.32], [0.42, 0.28, 0.20]])
HAIR_PALETTE = np.array([[0.05, 0.04, 0.04], [0.22, 0.14, 0.08], [0.62, 0.50, 0.30], [0.60, 0.60, 0.60]])


@dataclass
class Geometry:
    """A triangle soup with per-vertex local coordinates and per-triangle object ids."""

    vertices: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    local: list = field(default_factory=list)
    face_object: list = field(default_factory=list)
    n_vertices: int = 0

    def add(self, object_id: int, vertices: np.ndarray, faces: np.ndarray, local: np.ndarray) -> None:
        self.vertices.append(np.asarray(vertices, np.float64))
        self.faces.append(np.asarray(faces, np.int64) + self.n_vertices)
        self.local.append(np.asarray(local, np.float64))
        self.face_object.append(np.full(len(faces), object_id, np.int64))
        self.n_vertices += len(vertices)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self.vertices:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
        return (np.concatenate(self.vertices), np.concatenate(self.faces), np.concatenate(self.local),
                np.concatenate(self.face_object))


class ObjectTable:
    """Per-object kind, base colour and parameters, shared by the static world and the moving cars."""

    def __init__(self):
        self.kind: list[int] = []
        self.colour: list[np.ndarray] = []
        self.params: list[np.ndarray] = []

    def new(self, kind: int, colour=(0.5, 0.5, 0.5), params=None) -> int:
        p = np.zeros(N_PARAMS)
        if params is not None:
            for k, v in params.items():
                p[k] = v
        self.kind.append(kind)
        self.colour.append(np.asarray(colour, np.float64))
        self.params.append(p)
        return len(self.kind) - 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.asarray(self.kind, np.int64), np.asarray(self.colour), np.asarray(self.params)


# --- primitive builders: (vertices, faces, local) in an object frame -------------------------------------------
def grid_quads(P: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate a (rows, cols) grid of points P (r, c, 3) with local coordinates L (r, c, 3)."""
    r, c = P.shape[:2]
    idx = np.arange(r * c).reshape(r, c)
    a, b, d, e = idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, d], -1).reshape(-1, 3)])
    return P.reshape(-1, 3), faces, L.reshape(-1, 3)


def box(lo, hi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axis-aligned box with separate vertices per face; local = the vertex positions."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    V, F = [], []
    for q in quads:
        base = len(V)
        V.extend(corners[list(q)])
        F.extend([(base, base + 1, base + 2), (base, base + 2, base + 3)])
    V = np.array(V)
    return V, np.array(F), V.copy()


def cylinder(radius: float, height: float, segments: int = 12, z0: float = 0.0):
    """Cylinder along z from z0 to z0 + height, with caps; local = vertex positions."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
    bottom = np.concatenate([ring, np.full((segments, 1), z0)], 1)
    top = np.concatenate([ring, np.full((segments, 1), z0 + height)], 1)
    V = np.concatenate([bottom, top, [[0, 0, z0], [0, 0, z0 + height]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, j, j + segments], -1), np.stack([i, j + segments, i + segments], -1)])
    caps = np.concatenate([np.stack([np.full(segments, 2 * segments), j, i], -1),
                           np.stack([np.full(segments, 2 * segments + 1), i + segments, j + segments], -1)])
    return V, np.concatenate([side, caps]), V.copy()


@functools.lru_cache(maxsize=4)
def icosphere(subdivisions: int = 2):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def transform(T: np.ndarray, V: np.ndarray) -> np.ndarray:
    return se3.transform_points(T, V)


# --- cars ---------------------------------------------------------------------------------------------------
@dataclass
class CarShape:
    length: float
    width: float
    height: float
    colour: np.ndarray

    @property
    def size_lwh(self) -> np.ndarray:
        return np.array([self.length, self.width, self.height])


def random_car(rng: np.random.Generator) -> CarShape:
    return CarShape(float(rng.uniform(3.9, 4.8)), float(rng.uniform(1.72, 1.9)), float(rng.uniform(1.42, 1.62)),
                    CAR_PALETTE[rng.integers(len(CAR_PALETTE))] * rng.uniform(0.9, 1.05))


def car_parts(table: ObjectTable, shape: CarShape) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Car mesh in its box frame (centred, x forward, z up): (object id, V, F, local) per part."""
    L, W, H = shape.length, shape.width, shape.height
    bottom = -H / 2
    body_top = bottom + 0.95
    cx0, cx1 = -L / 2 + 0.55, L / 2 - 1.25
    car = table.new(CAR, shape.colour, {C_LENGTH: L, C_WIDTH: W, C_HEIGHT: H, C_BODY_TOP: body_top,
                                        C_CABIN_X0: cx0, C_CABIN_X1: cx1})
    parts = []
    V, F, Lc = box((-L / 2, -W / 2, bottom + 0.25), (L / 2, W / 2, body_top))
    parts.append((car, V, F, Lc))
    V, F, Lc = box((cx0, -W / 2 + 0.08, body_top - 0.01), (cx1, W / 2 - 0.08, H / 2))
    parts.append((car, V, F, Lc))
    r, w = 0.33, 0.22
    for x in (-L / 2 + 0.85, L / 2 - 0.85):
        for side in (-1, 1):
            tyre = table.new(TYRE, (0.06, 0.06, 0.07), {0: r, 1: w / 2})
            V, F, Lw = cylinder(r, w, 14, z0=-w / 2)  # axis z in the wheel frame
            # wheel frame -> car frame: wheel z along car y
            R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
            T = se3.make(R, np.array([x, side * (W / 2 - w / 2 + 0.01), bottom + r]))
            parts.append((tyre, transform(T, V), F, Lw))
    return parts


# --- pedestrians ------------------------------------------------------------------------------------------------
@dataclass
class PersonShape:
    """A standing figure mid-stride: legs, torso and arms as boxes, a sphere for the head (metres)."""

    height: float
    torso_width: float
    torso_depth: float
    stride: float  # front foot to back foot, centre to centre
    head_radius: float
    shirt: np.ndarray
    trousers: np.ndarray
    skin: np.ndarray
    hair: np.ndarray

    LEG_DEPTH = 0.16
    LEG_WIDTH = 0.14
    ARM_DEPTH = 0.10
    ARM_WIDTH = 0.08

    @property
    def size_lwh(self) -> np.ndarray:
        """The figure's exact bounding box (x forward, centred)."""
        length = max(self.stride + self.LEG_DEPTH, self.stride + self.ARM_DEPTH, self.torso_depth,
                     2 * self.head_radius)
        return np.array([length, self.torso_width + 2 * self.ARM_WIDTH, self.height])


def random_person(rng: np.random.Generator) -> PersonShape:
    """Adult proportions: 1.55-1.90 m tall, about 0.55 m across the arms, head radius about height / 15."""
    height = float(rng.uniform(1.55, 1.90))
    return PersonShape(height, float(rng.uniform(0.34, 0.42)), float(rng.uniform(0.22, 0.28)),
                       float(rng.uniform(0.12, 0.32)), height / 15.0,
                       SHIRT_PALETTE[rng.integers(len(SHIRT_PALETTE))] * rng.uniform(0.85, 1.1),
                       TROUSER_PALETTE[rng.integers(len(TROUSER_PALETTE))] * rng.uniform(0.85, 1.1),
                       SKIN_PALETTE[rng.integers(len(SKIN_PALETTE))] * rng.uniform(0.95, 1.05),
                       HAIR_PALETTE[rng.integers(len(HAIR_PALETTE))])


def person_parts(table: ObjectTable, shape: PersonShape) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Person mesh in its box frame (centred, x forward, z up): (object id, V, F, local) per part; the head's local
    coordinates are centred on the head, the others are box-frame coordinates."""
    h, r = shape.height, shape.head_radius
    bottom = -h / 2
    hip = bottom + 0.47 * h
    shoulder = h / 2 - 2 * r - 0.02
    half_w, half_s = shape.torso_width / 2, shape.stride / 2
    legs = table.new(PERSON, shape.trousers, {P_PART: PART_CLOTHING})
    top = table.new(PERSON, shape.shirt, {P_PART: PART_CLOTHING})
    head = table.new(PERSON, shape.skin, {P_PART: PART_HEAD, P_RADIUS: r})
    table.params[head][P_HAIR] = shape.hair
    lw, ld, aw, ad = shape.LEG_WIDTH, shape.LEG_DEPTH, shape.ARM_WIDTH, shape.ARM_DEPTH
    parts = []
    for side, x in ((-1, half_s), (1, -half_s)):  # one foot forward, the other back
        y = side * (half_w - lw / 2)
        parts.append((legs, *box((x - ld / 2, y - lw / 2, bottom), (x + ld / 2, y + lw / 2, hip + 0.04))))
    td = shape.torso_depth / 2
    parts.append((top, *box((-td, -half_w, hip), (td, half_w, shoulder + 0.04))))
    for side, x in ((-1, -half_s), (1, half_s)):  # arms swing against the legs
        y = side * (half_w + aw / 2)
        parts.append((top, *box((x - ad / 2, y - aw / 2, hip + 0.02), (x + ad / 2, y + aw / 2, shoulder))))
    V, F = icosphere(2)
    V = V * r
    parts.append((head, V + np.array([0.0, 0.0, h / 2 - r]), F, V.copy()))
    return [(oid, np.asarray(v, float), np.asarray(f, np.int64), np.asarray(lc, float)) for oid, v, f, lc in parts]


# --- the static street ----------------------------------------------------------------------------------------
@dataclass
class StreetLayout:
    crosswalks: np.ndarray  # arc lengths of zebra crossing centres
    parked: list  # (CarShape, T_world_from_box)
    poles: list  # (s, side)
    trees: list  # (s, side)


def build_street(rng: np.random.Generator, road: Road, table: ObjectTable,
                 length_m: float) -> tuple[Geometry, StreetLayout]:
    """Build the static street along `road` between road.s_min and road.s_max."""
    geo = Geometry()
    _ground_surfaces(geo, table, road)
    _facades(geo, table, rng, road)
    crosswalks = _crosswalk_positions(rng, length_m)
    poles = _poles(geo, table, rng, road)
    trees = _trees(geo, table, rng, road, poles)
    parked = _parked_cars(geo, table, rng, road, crosswalks)
    return geo, StreetLayout(crosswalks, parked, poles, trees)


def _ground_surfaces(geo: Geometry, table: ObjectTable, road: Road) -> None:
    """The road, both kerbs and both sidewalks, as ribbons sampled every metre along the road."""
    s0, s1 = road.s_min, road.s_max
    n = int(np.ceil((s1 - s0) / 1.0)) + 1
    s = np.linspace(s0, s1, n)

    def ribbon(object_id, ys, dzs, local_fn):
        """Grid over s x (y, dz) pairs: ys/dzs are lists of the cross-section's points."""
        P = np.stack([road.point(s, y, dz) for y, dz in zip(ys, dzs)], axis=1)
        Lc = np.stack([local_fn(s, y, dz) for y, dz in zip(ys, dzs)], axis=1)
        geo.add(object_id, *grid_quads(P, Lc))

    def along_and_across(s_, y, dz):  # road and sidewalk texture coordinates: (arc length, lateral offset)
        return np.stack([s_, np.full_like(s_, y), np.zeros_like(s_)], -1)

    def along_and_up(s_, y, dz):  # kerb: (arc length, height)
        return np.stack([s_, np.full_like(s_, dz), np.zeros_like(s_)], -1)

    # (winding does not matter: shading and LiDAR use normals turned towards the ray)
    ribbon(table.new(ROAD, (0.33, 0.33, 0.34)), [-ROAD_HALF_WIDTH, ROAD_HALF_WIDTH], [0.0, 0.0], along_and_across)
    curb_id = table.new(CURB, (0.68, 0.67, 0.65))
    sidewalk_id = table.new(SIDEWALK, (0.62, 0.60, 0.57))
    for side in (-1.0, 1.0):
        y_k = side * ROAD_HALF_WIDTH
        ribbon(curb_id, [y_k, y_k], [-0.05, CURB_HEIGHT], along_and_up)
        ribbon(sidewalk_id, [y_k, side * (FACADE_OFFSET + 2.0)], [CURB_HEIGHT, CURB_HEIGHT], along_and_across)


def _facades(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road) -> None:
    """Contiguous buildings on both sides (each with its own setback, height, colour and window grid), and the
    end walls closing the street."""
    s0, s1 = road.s_min, road.s_max
    for side in (-1.0, 1.0):
        sa = s0
        while sa < s1 - 1e-6:
            sb = min(s1, sa + rng.uniform(8.0, 18.0))
            if s1 - sb < 4.0:
                sb = s1
            _building(geo, table, rng, road, side, sa, sb)
            sa = sb
    for s_end, direction in ((s0, 1.0), (s1, -1.0)):
        bid = _facade_object(table, rng, height=15.0)
        ys = np.linspace(-(FACADE_OFFSET + 2.5), FACADE_OFFSET + 2.5, 2) * direction
        dz = np.array([-0.3, 15.0])
        P = np.stack([[road.point(np.array(s_end), y, z) for y in ys] for z in dz])
        Lc = np.stack([[[y * direction + 30.0, z, 0.0] for y in ys] for z in dz])
        geo.add(bid, *grid_quads(P, Lc))


def _crosswalk_positions(rng: np.random.Generator, length_m: float) -> np.ndarray:
    """Arc lengths of the zebra crossings: about one per 40 m inside the drive (one beyond its end if short)."""
    n_cross = max(1, int(round(length_m / 40.0)))
    return np.sort(rng.uniform(0.25 * length_m, 0.85 * length_m, n_cross)) if length_m > 15 else \
        np.array([length_m + 6.0])


def _poles(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road) -> list:
    """Poles with signs on both sidewalks; their (s, side)."""
    poles = []
    for side in (-1.0, 1.0):
        x = road.s_min + rng.uniform(3.0, 10.0)
        while x < road.s_max - 3.0:
            poles.append((x, side))
            _pole(geo, table, rng, road, x, side)
            x += rng.uniform(11.0, 17.0)
    return poles


def _trees(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road, poles: list) -> list:
    """Trees on both sidewalks, clear of the poles; their (s, side)."""
    trees = []
    for side in (-1.0, 1.0):
        x = road.s_min + rng.uniform(2.0, 8.0)
        while x < road.s_max - 3.0:
            if all(abs(x - p) > 2.5 for p, sd in poles if sd == side):
                trees.append((x, side))
                _tree(geo, table, rng, road, x, side)
            x += rng.uniform(8.0, 15.0)
    return trees


def _parked_cars(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road,
                 crosswalks: np.ndarray) -> list:
    """Cars parked along both kerbs, with gaps, clear of the crossings; their (CarShape, T_world_from_box)."""
    def clear_of_crossings(x, half):
        return bool(np.all(np.abs(crosswalks - x) > half + 2.0))

    parked = []
    for side in (-1.0, 1.0):
        x = road.s_min + rng.uniform(4.0, 8.0)
        while x < road.s_max - 6.0:
            shape = random_car(rng)
            xc = x + shape.length / 2
            if clear_of_crossings(xc, shape.length / 2) and rng.uniform() > 0.12:
                y = side * (LANE_WIDTH + PARKING_WIDTH / 2 + rng.uniform(-0.1, 0.1))
                T = road.frame(np.array(xc), y, backwards=side > 0)
                T = T @ se3.make(np.eye(3), np.array([0.0, 0.0, shape.height / 2]))
                for object_id, V, F, Lc in car_parts(table, shape):
                    geo.add(object_id, transform(T, V), F, Lc)
                parked.append((shape, T))
            x += shape.length + rng.uniform(0.8, 2.5) + (rng.uniform(4.0, 10.0) if rng.uniform() < 0.25 else 0.0)
    return parked


def _facade_object(table: ObjectTable, rng: np.random.Generator, height: float) -> int:
    floor_h = rng.uniform(2.8, 3.4)
    spacing = rng.uniform(2.3, 3.6)
    win_w = rng.uniform(0.9, min(1.6, spacing - 0.6))
    colour = FACADE_PALETTE[rng.integers(len(FACADE_PALETTE))] * rng.uniform(0.85, 1.08)
    frame = np.array([0.92, 0.91, 0.88]) if rng.uniform() < 0.6 else colour * 0.55
    band = FACADE_PALETTE[rng.integers(len(FACADE_PALETTE))] * rng.uniform(0.5, 0.9)
    p = {F_FLOOR_H: floor_h, F_WIN_W: win_w, F_WIN_H: rng.uniform(1.2, 1.7), F_SPACING: spacing,
         F_GROUND_H: rng.uniform(3.6, 4.4), F_HEIGHT: height, F_SILL: rng.uniform(0.7, 0.95),
         F_MODULE_W: rng.uniform(3.0, 4.6), F_STYLE: float(rng.integers(3)), F_SEED: float(rng.integers(1, 2**20))}
    oid = table.new(FACADE, colour, p)
    table.params[oid][F_FRAME] = frame
    table.params[oid][F_BAND] = band
    return oid


def _building(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road, side: float, sa: float,
              sb: float) -> None:
    height = rng.uniform(7.0, 16.0)
    setback = rng.uniform(0.0, 1.2)
    oid = _facade_object(table, rng, height)
    y_f = side * (FACADE_OFFSET + setback)
    n = max(2, int(np.ceil((sb - sa) / 1.0)) + 1)
    s = np.linspace(sa, sb, n)
    dz = np.array([-0.3, height])
    P = np.stack([road.point(s, y_f, z) for z in dz], axis=1)
    Lc = np.stack([np.stack([s - sa, np.full_like(s, z), np.zeros_like(s)], -1) for z in dz], axis=1)
    geo.add(oid, *grid_quads(P, Lc))
    # side walls (visible where the neighbour is set back further), plain: local z = 1
    depth = 6.0
    for s_end in (sa, sb):
        ys = np.array([y_f, y_f + side * depth])
        P = np.stack([[road.point(np.array(s_end), y, z) for y in ys] for z in dz])
        Lc = np.stack([[[abs(y - y_f), z, 1.0] for y in ys] for z in dz])
        geo.add(oid, *grid_quads(P, Lc))


def _pole(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road, s: float, side: float) -> None:
    height = rng.uniform(4.0, 6.0)
    pid = table.new(POLE, np.array([0.42, 0.44, 0.46]) * rng.uniform(0.85, 1.15))
    T = road.frame(np.array(s), side * (ROAD_HALF_WIDTH + 0.45))
    T[:3, 3] += [0, 0, CURB_HEIGHT - 0.05]
    V, F, Lc = cylinder(0.07, height, 10)
    geo.add(pid, transform(T, V), F, Lc)
    if rng.uniform() < 0.75:
        half = rng.uniform(0.3, 0.4)
        kind = float(rng.integers(4))
        colour = [(0.10, 0.30, 0.75), (0.80, 0.08, 0.08), (0.95, 0.78, 0.10), (0.95, 0.95, 0.95)][int(kind)]
        sid = table.new(SIGN, colour, {S_TYPE: kind, S_HALF: half})
        z = rng.uniform(2.2, 2.8) + half
        V, F, Lc = box((-half, -0.02, -half), (half, 0.02, half))
        # facing along the road (towards oncoming traffic on its side) or towards the street
        yaw = (np.pi / 2 if side < 0 else -np.pi / 2) if rng.uniform() < 0.6 else 0.0
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
        off = se3.make(Rz, np.array([0.0, -side * 0.1, z]))
        geo.add(sid, transform(T @ off, V), F, Lc)


def _tree(geo: Geometry, table: ObjectTable, rng: np.random.Generator, road: Road, s: float, side: float) -> None:
    T = road.frame(np.array(s), side * (ROAD_HALF_WIDTH + 1.5))
    T[:3, 3] += [0, 0, CURB_HEIGHT - 0.05]
    trunk_h = rng.uniform(2.4, 3.4)
    tid = table.new(TRUNK, np.array([0.34, 0.25, 0.17]) * rng.uniform(0.8, 1.1))
    V, F, Lc = cylinder(rng.uniform(0.13, 0.2), trunk_h + 0.5, 10)
    geo.add(tid, transform(T, V), F, Lc)
    r = rng.uniform(1.3, 2.0)
    green = np.array([rng.uniform(0.15, 0.3), rng.uniform(0.35, 0.5), rng.uniform(0.1, 0.2)])
    cid = table.new(CROWN, green, {0: r})
    V, F = icosphere(2)
    # lumpy, slightly elongated crown: radial bumps from a few smooth lobes
    dirs = rng.normal(size=(5, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    bumps = 1.0 + 0.12 * np.tanh(3 * (V @ dirs.T - 0.5)).sum(1) / 2
    r_z = r * rng.uniform(1.0, 1.3)
    V = V * bumps[:, None] * np.array([r, r, r_z])
    Lc = V.copy()
    C = se3.make(np.eye(3), np.array([0.0, 0.0, trunk_h + 0.75 * r_z]))  # lowest leaves ~2 m up
    geo.add(cid, transform(T @ C, V), F, Lc)
