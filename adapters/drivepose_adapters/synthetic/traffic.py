"""Moving cars: tracks along the lanes, their boxes, and their meshes at any time."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepose.geometry import se3
from drivepose.geometry.interpolation import interpolate_poses
from drivepose.model import Boxes

from .render import MeshScene
from .road import LANE_WIDTH, Road
from .world import CarShape, ObjectTable, car_parts, random_car, transform


@dataclass
class MovingCar:
    instance_id: int
    shape: CarShape
    T_world_from_box: np.ndarray  # (N, 4, 4) at the sweep timestamps
    parts: list  # (object id, V, F, local) in the box frame


def moving_cars(rng: np.random.Generator, road: Road, table: ObjectTable, count: int, timestamps_ns: np.ndarray,
                ego_s: np.ndarray, first_id: int) -> list[MovingCar]:
    """`count` cars: even ones oncoming in the left lane, odd ones ahead of the ego car in its lane."""
    seconds = (timestamps_ns - timestamps_ns[0]) * 1e-9
    duration = max(seconds[-1], 1e-9)
    ego_speed = (ego_s[-1] - ego_s[0]) / duration
    cars = []
    for j in range(count):
        shape = random_car(rng)
        if j % 2 == 0:  # oncoming: meets the ego car around the middle of the drive
            speed = rng.uniform(6.0, 9.0)
            meet = ego_s[0] + rng.uniform(0.3, 0.7) * (ego_s[-1] - ego_s[0]) + 12.0 * (j // 2)
            t_meet = rng.uniform(0.3, 0.7) * duration
            s = meet + speed * (t_meet - seconds)
            y, backwards = LANE_WIDTH / 2, True
        else:  # ahead, about the ego's mean speed
            speed = ego_speed * rng.uniform(0.9, 1.1)
            s = ego_s[0] + 14.0 + 8.0 * (j // 2) + rng.uniform(0.0, 4.0) + speed * seconds
            y, backwards = -LANE_WIDTH / 2, False
        s = np.clip(s, road.s_min + 3.0, road.s_max - 3.0)
        T = road.frame(s, y, backwards=backwards) @ se3.make(np.eye(3), np.array([0.0, 0.0, shape.height / 2]))
        cars.append(MovingCar(first_id + j, shape, T, car_parts(table, shape)))
    return cars


def boxes(static_cars: list, cars: list[MovingCar], timestamps_ns: np.ndarray) -> Boxes:
    """One row per (object, sweep timestamp): parked cars (moving=False) and moving cars (moving=True)."""
    t, ids, T, size, moving = [], [], [], [], []
    for i, (shape, T_box) in enumerate(static_cars):
        t.append(timestamps_ns)
        ids.append(np.full(len(timestamps_ns), i))
        T.append(np.repeat(T_box[None], len(timestamps_ns), 0))
        size.append(np.repeat(shape.size_lwh[None], len(timestamps_ns), 0))
        moving.append(np.zeros(len(timestamps_ns), bool))
    for car in cars:
        t.append(timestamps_ns)
        ids.append(np.full(len(timestamps_ns), car.instance_id))
        T.append(car.T_world_from_box)
        size.append(np.repeat(car.shape.size_lwh[None], len(timestamps_ns), 0))
        moving.append(np.ones(len(timestamps_ns), bool))
    if not t:
        return Boxes.empty()
    n = sum(len(a) for a in t)
    return Boxes(np.concatenate(t).astype(np.int64), np.concatenate(ids).astype(np.int64), np.concatenate(T),
                 np.concatenate(size), np.concatenate(moving), np.full(n, "car", dtype="<U16"))


def scene_at(cars: list[MovingCar], timestamps_ns: np.ndarray, t_ns: int) -> MeshScene | None:
    """The moving cars at time `t_ns` (box poses interpolated like the trajectory), as a raycasting scene."""
    if not cars:
        return None
    V, F, L, O = [], [], [], []
    n = 0
    for car in cars:
        T = interpolate_poses(timestamps_ns, car.T_world_from_box, np.array([t_ns]), "clamp")[0]
        for object_id, v, f, lc in car.parts:
            V.append(transform(T, v))
            F.append(f + n)
            L.append(lc)
            O.append(np.full(len(f), object_id))
            n += len(v)
    return MeshScene(np.concatenate(V), np.concatenate(F), np.concatenate(L), np.concatenate(O))
