"""drivepose.odometry: the KISS-ICP wrapper (config, deskew time convention, errors, missing dependency)."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from drivepose import odometry
from drivepose.errors import ConfigError, DriveposeError, MissingDependencyError
from drivepose.geometry import se3

kiss_icp = pytest.importorskip("kiss_icp")

XI_PER_S = np.array([6.0, 0.3, 0.05, 0.01, -0.02, 0.2])  # constant screw motion: 6 m/s forward, turning


def true_pose(t_s: float) -> np.ndarray:
    return se3.exp(t_s * XI_PER_S)


class FakeKissICP:
    """Stands in for kiss_icp.kiss_icp.KissICP with kiss-icp's conventions and a perfect registration: the pose
    of a deskewed scan is the sensor's at its latest point; `last_delta` is the motion between the last two poses."""

    instances: list = []

    def __init__(self, config):
        self.config = config
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)
        self.calls: list[np.ndarray] = []
        FakeKissICP.instances.append(self)

    def register_frame(self, frame, timestamps):
        k = len(self.calls)
        self.calls.append(np.asarray(timestamps))
        t_latest = 0.1 * k + (float(np.max(timestamps)) if len(timestamps) else 0.0)
        new = np.eye(4) if k == 0 else se3.inverse(true_pose(0.0)) @ true_pose(t_latest)
        self.last_delta = se3.inverse(self.last_pose) @ new
        self.last_pose = new
        return frame, frame


@pytest.fixture
def fake_kiss(monkeypatch):
    import kiss_icp.kiss_icp

    FakeKissICP.instances = []
    monkeypatch.setattr(kiss_icp.kiss_icp, "KissICP", FakeKissICP)
    return FakeKissICP


def scans(n: int, points: int = 50):
    rng = np.random.default_rng(0)
    return [rng.uniform(-20, 20, (points, 4)).astype(np.float32) for _ in range(n)]


def test_deskewed_poses_refer_to_the_scan_timestamps(fake_kiss):
    """Per-point times from -50 to +50 ms around each timestamp: kiss-icp's pose (at the latest point) is moved back
    to the timestamp with its constant-velocity model, exactly for a constant motion once the motion is known."""
    n = 6
    t_ns = (np.arange(n) * 100_000_000).astype(np.int64)
    data = scans(n)
    times = [np.linspace(-0.05, 0.05, len(s)) for s in data]
    T = odometry.kiss_icp_odometry(data, t_ns, times, max_threads=1)
    (fake,) = fake_kiss.instances
    assert fake.config.data.deskew is True and all(len(c) == 50 for c in fake.calls)
    np.testing.assert_array_equal(T[0], np.eye(4))
    expected = np.stack([se3.inverse(true_pose(0.0)) @ true_pose(0.1 * k) for k in range(n)])
    # scan 0 is never deskewed (no motion known yet), so the motion model is exact from the third motion on
    np.testing.assert_allclose(T[3:], expected[3:], atol=1e-9)
    assert se3.relative_error(T[1], expected[1])[1] > 0.1  # scan 1: still at its latest point (+50 ms, 30 cm)


def test_without_per_point_times_deskew_is_off(fake_kiss):
    t_ns = (np.arange(4) * 100_000_000).astype(np.int64)
    T = odometry.kiss_icp_odometry(scans(4), t_ns, max_range_m=50.0, min_range_m=1.0, max_threads=1)
    (fake,) = fake_kiss.instances
    assert fake.config.data.deskew is False and all(len(c) == 0 for c in fake.calls)
    assert fake.config.data.max_range == 50.0 and fake.config.mapping.voxel_size == 0.5  # kiss-icp's default rule
    expected = np.stack([se3.inverse(true_pose(0.0)) @ true_pose(0.1 * k) for k in range(4)])
    np.testing.assert_allclose(T, expected, atol=1e-9)


def test_real_kiss_icp_on_a_static_scene_stays_put():
    rng = np.random.default_rng(1)
    # a box-shaped room with a floor: well-conditioned for ICP
    walls = [np.c_[rng.uniform(-10, 10, 3000), np.full(3000, s * 8.0), rng.uniform(-2, 4, 3000)] for s in (-1, 1)]
    walls += [np.c_[np.full(3000, s * 10.0), rng.uniform(-8, 8, 3000), rng.uniform(-2, 4, 3000)] for s in (-1, 1)]
    floor = np.c_[rng.uniform(-10, 10, 6000), rng.uniform(-8, 8, 6000), np.full(6000, -2.0)]
    pole = np.c_[np.full(500, 3.0), np.full(500, 2.0), rng.uniform(-2, 4, 500)]
    scan = np.concatenate(walls + [floor, pole])
    T = odometry.kiss_icp_odometry([scan] * 3, np.array([0, 100, 200]), max_threads=1)
    rot, trans = se3.relative_error(T, np.eye(4))
    assert T.shape == (3, 4, 4) and trans.max() < 0.01 and rot.max() < 0.05


def test_options_and_errors():
    cfg = odometry.kiss_icp_config(options={"adaptive_threshold.initial_threshold": 1.5,
                                            "mapping": {"voxel_size": 0.3, "max_points_per_voxel": 5}})
    assert cfg.adaptive_threshold.initial_threshold == 1.5 and cfg.mapping.voxel_size == 0.3
    assert cfg.mapping.max_points_per_voxel == 5
    with pytest.raises(ConfigError, match="no config field"):
        odometry.kiss_icp_config(options={"mapping.voxelsize": 0.3})
    with pytest.raises(ConfigError, match="no config field"):
        odometry.kiss_icp_config(options={"mapping": 0.3})  # a section, not a value
    with pytest.raises(ConfigError, match="max_range > min_range"):
        odometry.kiss_icp_config(max_range_m=5.0, min_range_m=10.0)
    with pytest.raises(DriveposeError, match="strictly increasing"):
        odometry.kiss_icp_odometry(scans(2), np.array([5, 5]))
    with pytest.raises(DriveposeError, match="too few to register"):
        odometry.kiss_icp_odometry([np.zeros((3, 3))], np.array([0]))
    with pytest.raises(DriveposeError, match="2 timestamps"):
        odometry.kiss_icp_odometry(scans(1, 200), np.array([0, 1]))


def test_missing_kiss_icp_fails_before_reading_a_scan(monkeypatch):
    for name in [m for m in sys.modules if m == "kiss_icp" or m.startswith("kiss_icp.")] + ["kiss_icp"]:
        monkeypatch.setitem(sys.modules, name, None)

    def never():
        raise AssertionError("a scan was read")
        yield

    with pytest.raises(MissingDependencyError, match=r"pip install 'drivepose\[kiss-icp\]'"):
        odometry.kiss_icp_odometry(never(), np.array([0]))
