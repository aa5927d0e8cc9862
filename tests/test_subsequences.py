"""Subsequences by travelled distance (the paper's 50 m / 30 m pieces)."""
from __future__ import annotations

import numpy as np
import pytest

from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory
from drivepose.subsequences import PRESETS, frames_trajectory, split_by_distance, split_preset

T0 = 1_600_000_000_000_000_000


def line(distances, dt_ns=100_000_000):
    """Trajectory along x with the given cumulative distances (m) per sample."""
    p = np.zeros((len(distances), 3))
    p[:, 0] = distances
    return Trajectory(T0 + np.arange(len(distances), dtype=np.int64) * dt_ns, se3.make(np.eye(3), p))


def spans(subs):
    return [(s.first_index, s.last_index) for s in subs]


def test_equal_pieces_share_boundaries():
    tr = line(np.arange(201.0))  # 1 m per sample, 200 m
    subs = split_by_distance(tr, 50)
    assert spans(subs) == [(0, 50), (50, 100), (100, 150), (150, 200)]
    assert [s.id for s in subs] == ["000", "001", "002", "003"]
    assert all(s.length_m == pytest.approx(50.0) for s in subs)
    assert subs[1].start_ns == T0 + 50 * 100_000_000 and subs[1].end_ns == T0 + 100 * 100_000_000


def test_piece_ends_at_first_sample_past_the_length():
    tr = line(np.arange(0.0, 100.0, 0.7))
    subs = split_by_distance(tr, 10)
    s = subs[0]
    assert s.first_index == 0 and s.last_index == 15  # 15 * 0.7 = 10.5 >= 10 > 14 * 0.7
    assert s.length_m == pytest.approx(10.5)
    for a, b in zip(subs, subs[1:]):
        assert b.first_index == a.last_index and a.length_m >= 10


def test_by_distance_not_time():
    # slow then fast: the first piece spans many more samples than the second
    d = np.concatenate([np.arange(0, 50, 0.5), 50 + np.arange(0, 60, 5.0)])
    subs = split_by_distance(line(d), 50)
    assert spans(subs) == [(0, 100), (100, 110)]


def test_stationary_vehicle():
    d = np.concatenate([np.zeros(30), np.arange(1.0, 101.0)])  # parked for 3 s, then 1 m per sample
    subs = split_by_distance(line(d), 50)
    assert spans(subs) == [(0, 79), (79, 129)]
    assert subs[0].length_m == pytest.approx(50.0)


def test_first_index_and_max_count():
    tr = line(np.arange(700.0))
    subs = split_by_distance(tr, 50, first_index=500)
    assert spans(subs) == [(500, 550), (550, 600), (600, 650)]  # the partial 650..699 (49 m) is dropped
    assert spans(split_by_distance(tr, 30, max_count=1)) == [(0, 30)]


def test_partial_last_piece():
    tr = line(np.arange(121.0))
    assert spans(split_by_distance(tr, 50)) == [(0, 50), (50, 100)]
    assert spans(split_by_distance(tr, 50, min_length_m=20)) == [(0, 50), (50, 100), (100, 120)]
    assert split_by_distance(tr, 50, min_length_m=20)[-1].length_m == pytest.approx(20.0)
    assert spans(split_by_distance(tr, 50, min_length_m=25)) == [(0, 50), (50, 100)]
    assert split_by_distance(line(np.arange(20.0)), 50) == []


def test_overlap():
    tr = line(np.arange(101.0))
    subs = split_by_distance(tr, 40, overlap_m=10)
    assert spans(subs) == [(0, 40), (30, 70), (60, 100)]


def test_id_format_and_curved_path():
    angle = np.linspace(0, np.pi, 181)
    R = np.stack([np.eye(3)] * len(angle))
    p = np.c_[10 * np.cos(angle), 10 * np.sin(angle), np.zeros_like(angle)]  # half circle, r = 10 m
    tr = Trajectory(T0 + np.arange(len(angle), dtype=np.int64), se3.make(R, p))
    quarter = 90 * 2 * 10 * np.sin(np.radians(0.5))  # path length of 90 one-degree chords (a bit under 5 pi)
    subs = split_by_distance(tr, quarter, id_format="piece_{:02d}")
    assert [s.id for s in subs] == ["piece_00", "piece_01"]
    assert spans(subs) == [(0, 90), (90, 180)]


def test_invalid_arguments():
    tr = line(np.arange(10.0))
    with pytest.raises(DriveposeError, match="length_m must be"):
        split_by_distance(tr, 0)
    with pytest.raises(DriveposeError, match="length_m must be"):
        split_by_distance(tr, float("nan"))
    with pytest.raises(DriveposeError, match="overlap_m must be"):
        split_by_distance(tr, 5, overlap_m=5)
    with pytest.raises(DriveposeError, match="max_count"):
        split_by_distance(tr, 5, max_count=0)
    with pytest.raises(DriveposeError, match="first_index 500 is outside the trajectory's 10 samples") as e:
        split_by_distance(tr, 5, first_index=500)
    assert e.value.fix


def test_presets():
    assert PRESETS["kitti360"] == {"length_m": 50.0, "first_index": 500}
    assert PRESETS["nuscenes"]["length_m"] == 30 and PRESETS["nuscenes"]["max_count"] == 1
    assert PRESETS["waymo"]["length_m"] == 50 and PRESETS["waymo"]["max_count"] == 1
    long = line(np.arange(0.0, 3000.0, 1.0))
    assert len(split_preset(long, "kitti360")) == (2999 - 500) // 50
    assert spans(split_preset(long, "nuscenes")) == [(0, 30)]
    assert spans(split_preset(long, "waymo")) == [(0, 50)]
    assert spans(split_preset(long, "pandaset")) == [(0, 50)]
    short = line(np.arange(0.0, 32.0, 0.4))  # 80 frames, 31.6 m: PandaSet keeps it whole
    assert spans(split_preset(short, "pandaset")) == [(0, 79)]
    assert split_preset(short, "waymo") == []
    assert spans(split_preset(long, "kitti360", first_index=0, max_count=2)) == [(0, 50), (50, 100)]
    with pytest.raises(DriveposeError, match="did you mean 'nuscenes'"):
        split_preset(long, "nuscene")


def test_frames_trajectory_uses_the_reference_sensor():
    t = T0 + np.arange(11, dtype=np.int64) * 100_000_000
    p = np.c_[np.arange(11.0), np.zeros(11), np.zeros(11)]
    ps = PoseSet("p", "cam", {"cam": se3.make(np.eye(3), [2.0, 0, 0])}, Trajectory(t, se3.make(np.eye(3), p)))
    frames = t[1:] - 50_000_000  # frames between rig samples
    tr = frames_trajectory(ps, frames)
    np.testing.assert_allclose(tr.positions[:, 0], np.arange(10) + 2.5)
    assert spans(split_by_distance(tr, 3)) == [(0, 3), (3, 6), (6, 9)]
