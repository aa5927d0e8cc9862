"""Zero-initialised pose corrections, the paper's pose model:

    T_world_from_sensor(t) = T_world_from_rig(t) . T_cor(t) . T_rig_from_sensor . E_cor(sensor)

- `ExtrinsicCorrection` holds `E_cor` = T_sensor_from_corrected_sensor for every non-reference sensor: 6 numbers
  (translation, rotation vector). The reference sensor (the LiDAR) has none: it fixes the gauge of the rig.
- `TrajectoryCorrection` holds `T_cor(t)` = T_rig_from_corrected_rig for one subsequence: a small MLP of
  normalised time (continuous trajectory correction, Ma et al. 2024) whose last layer is zero-initialised, plus
  optional per-sample residuals at the rig trajectory's timestamps (linearly interpolated between them) for the
  frame-to-frame jitter a smooth MLP cannot follow.

Parameters are stored in "units" (`translation_unit_m`, `rotation_unit_rad`) so that an Adam step moves
translation and rotation by comparable amounts of image motion; zero parameters are the identity.

Time (drivepose/temporal.py): where the run calibrates time offsets, `ExtrinsicCorrection` also holds a correction
`dt` per camera (`time_unit_s` per unit: 5 ms move an image about as much as 5 cm at 10 m/s). The rig of an image
is then the initial trajectory interpolated at the capture time, `SubsequenceData.rig_at(t + dt)` (the pose set's
own linear + SLERP model, differentiable in dt). Rolling-shutter lines and LiDAR points of sweeps that are not
motion-compensated take the corrected rig's motion from their frame's capture time to their own
(`motion_within_frame`), evaluated once per frame at knots over its readout or spin and interpolated between them
(`frame_motion`; `line_motion` for camera lines, `point_motion` and `sweep_motion` for sweep points).

At constant velocity a time offset is exactly an along-track translation, so the two parameters would share one
valley that Adam crawls along. `dt` is therefore parametrised *net of* the run's mean rig velocity `v_mean`
(`time_velocity`, in the rig frame): an image moves by its rig's motion over dt minus `dt . v_mean`, which only the
speed changes and turns of the drive see, while `E_cor`'s translation keeps the mean. The physical extrinsic is
recovered by `T_rig_from_sensor = Trans(-dt . v_mean) . T_rig_from_sensor_init . E_cor`
(`ExtrinsicCorrection.rig_translation_of_time`).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import nn

from drivepose.geometry import se3_torch
from drivepose.geometry.se3_torch import from_rotvec_translation

from .encoding import fourier_features


def twist_to_transform(twist: torch.Tensor) -> torch.Tensor:
    """(..., 6) = (translation m, rotation vector rad) -> (..., 4, 4), the R3 x SO3 parametrisation."""
    return from_rotvec_translation(twist[..., 3:], twist[..., :3])


class ExtrinsicCorrection(nn.Module):
    """`E_cor` for each corrected sensor; `groups` > 1 keeps one independent set per group (per-subsequence
    calibration), otherwise one set is shared by every subsequence."""

    def __init__(self, sensors: Sequence[str], groups: int = 1, translation_unit_m: float = 0.05,
                 rotation_unit_rad: float = 0.01, time_sensors: Sequence[str] = (), time_unit_s: float = 0.005):
        super().__init__()
        self.sensors = list(sensors)
        self.index = {s: i for i, s in enumerate(self.sensors)}
        self.groups = groups
        self.register_buffer("units", torch.tensor([translation_unit_m] * 3 + [rotation_unit_rad] * 3))
        self.params = nn.Parameter(torch.zeros(groups, len(self.sensors), 6))
        # Registered only when time is calibrated: a run without it has the state (and checkpoints) it always had.
        self.time_sensors = list(time_sensors)
        self.time_index = {s: i for i, s in enumerate(self.time_sensors)}
        self.time_unit_s = float(time_unit_s)
        self.time_params = nn.Parameter(torch.zeros(groups, len(self.time_sensors))) if self.time_sensors else None
        if self.time_sensors:
            self.register_buffer("time_velocity", torch.zeros(3))  # v_mean, m/s in the rig frame

    def set_time_velocity(self, velocity_rig: np.ndarray) -> None:
        """The run's mean rig velocity (m/s, rig frame) that `dt` is parametrised net of (module docstring)."""
        if self.time_params is not None:
            self.time_velocity.copy_(torch.as_tensor(np.asarray(velocity_rig, dtype=np.float32)))

    def rig_translation_of_time(self, sensor: str) -> np.ndarray:
        """(3,) the rig-frame translation -dt . v_mean that turns `sensor`'s learnt extrinsic into the physical
        one (median dt over groups); zero without a time correction."""
        if self.time_params is None:
            return np.zeros(3)
        ms = self.time_corrections_ms().get(sensor, 0.0)
        return -ms * 1e-3 * self.time_velocity.detach().cpu().double().numpy()

    def pose_parameters(self) -> list[nn.Parameter]:
        """Every parameter an optimizer of the calibration moves (E_cor, and dt where time is calibrated)."""
        return [self.params] + ([self.time_params] if self.time_params is not None else [])

    def time_offsets_s(self, names: Sequence[str], group: int = 0) -> torch.Tensor | None:
        """(len(names),) dt corrections in seconds (0 for sensors without one); None when time is not calibrated."""
        if self.time_params is None:
            return None
        zero = self.time_params.new_zeros(())
        rows = [self.time_params[group, self.time_index[n]] if n in self.time_index else zero for n in names]
        return torch.stack(rows) * self.time_unit_s if rows else self.time_params.new_zeros(0)

    def time_prior(self) -> torch.Tensor:
        """Mean squared dt correction (units): what holds dt where the motion says nothing about it."""
        if self.time_params is None:
            return self.params.new_zeros(())
        return (self.time_params ** 2).mean()

    def time_corrections_ms(self) -> dict[str, float]:
        """Per sensor: the dt correction in milliseconds (median over groups)."""
        if self.time_params is None:
            return {}
        with torch.no_grad():
            ms = (self.time_params * self.time_unit_s * 1e3).detach().cpu().double()
        return {s: float(ms[:, i].median()) for s, i in self.time_index.items()}

    def twists(self, group: int = 0) -> torch.Tensor:
        """(S, 6) corrections in metres / radians."""
        return self.params[group] * self.units

    def T_sensor_from_corrected(self, names: Sequence[str], group: int = 0) -> torch.Tensor:
        """(len(names), 4, 4) `E_cor` of the named sensors; identity for sensors without a correction."""
        zero = torch.zeros(6, dtype=self.params.dtype, device=self.params.device)
        tw = self.twists(group)
        rows = [tw[self.index[n]] if n in self.index else zero for n in names]
        return twist_to_transform(torch.stack(rows)) if rows else zero.new_zeros(0, 4, 4)

    def magnitudes(self) -> dict[str, dict[str, float]]:
        """Per sensor: rotation (deg) and translation (cm) of the correction (median over groups)."""
        with torch.no_grad():
            tw = (self.params * self.units).detach().cpu().double()
        out = {}
        for s, i in self.index.items():
            rot = torch.linalg.vector_norm(tw[:, i, 3:], dim=-1).median().item()
            trans = torch.linalg.vector_norm(tw[:, i, :3], dim=-1).median().item()
            out[s] = {"rot_deg": float(np.degrees(rot)), "trans_cm": 100.0 * trans}
        return out


class TrajectoryCorrection(nn.Module):
    """`T_cor(tau)` of one subsequence, tau = time normalised to [-1, 1] over the subsequence.

    `knots_tau` are the rig trajectory's sample times (normalised) inside the subsequence: per-sample residuals
    live there. The MLP input is a Fourier encoding of tau whose bands are annealed coarse-to-fine
    (`set_frequency_weights`), so early on only a smooth correction can be expressed.
    """

    def __init__(self, knots_tau: np.ndarray, n_frequencies: int = 6, hidden: int = 64, layers: int = 2,
                 translation_unit_m: float = 0.05, rotation_unit_rad: float = 0.005, residuals: bool = True):
        super().__init__()
        self.n_frequencies = n_frequencies
        self.register_buffer("knots", torch.as_tensor(np.asarray(knots_tau, dtype=np.float32)))
        self.register_buffer("units", torch.tensor([translation_unit_m] * 3 + [rotation_unit_rad] * 3))
        self.register_buffer("frequency_weights", torch.ones(max(n_frequencies, 1)))
        dims = [1 + 2 * n_frequencies] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.ReLU()]
        last = nn.Linear(dims[-1], 6)
        nn.init.zeros_(last.weight)  # T_cor starts at exactly the identity
        nn.init.zeros_(last.bias)
        self.mlp = nn.Sequential(*mods, last)
        self.residuals = nn.Parameter(torch.zeros(len(self.knots), 6)) if residuals else None

    @property
    def finest_period_tau(self) -> float:
        """The period (in tau) of the MLP's finest Fourier band; without bands, the whole span."""
        return 2.0 ** (1 - self.n_frequencies) if self.n_frequencies else 2.0

    def set_frequency_weights(self, weights: Sequence[float]) -> None:
        if self.n_frequencies:
            self.frequency_weights.copy_(torch.as_tensor(weights, dtype=torch.float32))

    def twists(self, tau: torch.Tensor) -> torch.Tensor:
        """(N,) normalised times -> (N, 6) corrections (metres, radians)."""
        enc = fourier_features(tau[:, None], self.n_frequencies,
                               self.frequency_weights if self.n_frequencies else None)
        out = self.mlp(enc)
        if self.residuals is not None and len(self.knots) > 1:
            out = out + self._interpolate_residuals(tau)
        elif self.residuals is not None:
            out = out + self.residuals[:1]
        return out * self.units

    def _interpolate_residuals(self, tau: torch.Tensor) -> torch.Tensor:
        # Linear interpolation between knots, the same model as the trajectory itself (linear + SLERP).
        k = self.knots
        i0 = torch.clamp(torch.searchsorted(k, tau.contiguous(), right=True) - 1, 0, len(k) - 2)
        a = ((tau - k[i0]) / (k[i0 + 1] - k[i0])).clamp(0.0, 1.0)[:, None]
        return (1.0 - a) * self.residuals[i0] + a * self.residuals[i0 + 1]

    def T_rig_from_corrected(self, tau: torch.Tensor) -> torch.Tensor:
        """(N, 4, 4) `T_cor` at normalised times tau."""
        return twist_to_transform(self.twists(tau))


def compose_sensor_poses(T_local_from_rig: torch.Tensor, T_cor: torch.Tensor, T_rig_from_sensor: torch.Tensor,
                         E_cor: torch.Tensor) -> torch.Tensor:
    """T_local_from_sensor = T_local_from_rig . T_cor . T_rig_from_sensor . E_cor (all (N, 4, 4))."""
    return T_local_from_rig @ T_cor @ T_rig_from_sensor @ E_cor


def image_rig_poses(data, extrinsic: ExtrinsicCorrection, group: int = 0) -> torch.Tensor:
    """(n_images, 4, 4) T_local_from_rig of every image of `data` (a `SubsequenceData`) at its capture time, with
    the calibrated dt corrections where the run has them (net of the mean velocity: module docstring): the one
    place every stage takes the images' rig."""
    dt = extrinsic.time_offsets_s(data.cameras, group)
    if dt is None:
        return data.image_T_local_from_rig
    dt = dt[data.image_sensor]
    mean_shift = torch.cat([-dt[:, None] * extrinsic.time_velocity, torch.zeros_like(dt)[:, None].expand(-1, 3)], 1)
    return data.rig_at(data.image_time_s + dt) @ twist_to_transform(mean_shift)


def image_capture_tau(data, extrinsic: ExtrinsicCorrection, group: int = 0) -> torch.Tensor:
    """(n_images,) tau of each image's capture time with the calibrated dt correction: where the image's T_cor is
    taken, so that it corrects the trajectory at the instant `image_rig_poses` interpolates it."""
    dt = extrinsic.time_offsets_s(data.cameras, group)
    return data.image_tau if dt is None else data.image_tau + dt[data.image_sensor] * data.tau_per_s


def image_capture_time_s(data, extrinsic: ExtrinsicCorrection, group: int = 0) -> torch.Tensor:
    """(n_images,) each image's capture time (s from the subsequence's t0) with the calibrated dt correction."""
    dt = extrinsic.time_offsets_s(data.cameras, group)
    return data.image_time_s if dt is None else data.image_time_s + dt[data.image_sensor]


class FrameMotion:
    """The corrected rig's motion over some frames (a rolling-shutter image's readout, a raw sweep's spin), for a
    batch of observations (`frame_motion`): per frame, the rig's pose at its capture time and at its knots
    (sorted times around it) with the body-frame step (translation, rotation vector) from each knot to the next;
    per observation, the index `frame` of its frame among them."""

    def __init__(self, T_capture: torch.Tensor, knot_s: torch.Tensor, T_knot: torch.Tensor, steps: torch.Tensor,
                 frame: torch.Tensor):
        self.T_capture, self.knot_s, self.T_knot, self.steps, self.frame = T_capture, knot_s, T_knot, steps, frame

    def _rig(self, within_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The rig at each observation's time as its (N, 4, 4) pose at the knot before and the (N, 3) rotation
        vector and translation of its body-frame motion since: linear in translation and SLERP in rotation between
        knots, continued past the ends (the trajectory model)."""
        knots = self.knot_s[self.frame]  # (N, K) times from the capture time
        i = (torch.searchsorted(knots, within_s.detach()[:, None].contiguous(), right=True)[:, 0] - 1).clamp(
            0, knots.shape[1] - 2)
        k0, k1 = knots.gather(1, i[:, None])[:, 0], knots.gather(1, i[:, None] + 1)[:, 0]
        a = ((within_s - k0) / (k1 - k0).clamp(min=1e-9))[:, None]
        step = self.steps[self.frame, i]
        return self.T_knot[self.frame, i], a * step[:, 3:], a * step[:, :3]

    def at(self, within_s: torch.Tensor) -> torch.Tensor:
        """(N, 4, 4) the motion, in the local frame, from each observation's capture time to `within_s` (N,)
        later: left-multiplied onto a sensor's pose at the capture time it gives the pose at that time."""
        T_knot, rotvec, t = self._rig(within_s)
        return T_knot @ from_rotvec_translation(rotvec, t) @ se3_torch.inverse(self.T_capture[self.frame])

    def apply(self, within_s: torch.Tensor, points_local: torch.Tensor) -> torch.Tensor:
        """(N, 3) `at(within_s) . points_local`, in vector products (as `undo`)."""
        T_knot, rotvec, t = self._rig(within_s)
        T0 = self.T_capture[self.frame]
        in_rig = _rotate(se3_torch.so3_exp(rotvec), _rotate_back(T0[:, :3, :3], points_local - T0[:, :3, 3])) + t
        return _rotate(T_knot[:, :3, :3], in_rig) + T_knot[:, :3, 3]

    def undo(self, within_s: torch.Tensor, points_local: torch.Tensor) -> torch.Tensor:
        """(N, 3) `at(within_s)^-1 . points_local`: a point as a camera's capture-time pose must see it to see it
        from its line's pose. Vector products instead of 4x4 ones: this runs on every observation of stage 0 and
        the refinement, where batched 4x4 products (and their gradients) are most of the CPU time."""
        T_knot, rotvec, t = self._rig(within_s)
        T0 = self.T_capture[self.frame]
        in_rig = _rotate_back(se3_torch.so3_exp(rotvec), _rotate_back(T_knot[:, :3, :3], points_local -
                                                                       T_knot[:, :3, 3]) - t)
        return _rotate(T0[:, :3, :3], in_rig) + T0[:, :3, 3]


def _rotate(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(N, 3) R v for (N, 3, 3) R, elementwise (small batched matrix products are slow on a CPU)."""
    return (R * v[:, None, :]).sum(-1)


def _rotate_back(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(N, 3) R^T v for (N, 3, 3) R."""
    return (R * v[:, :, None]).sum(-2)


KNOTS_PER_PERIOD = 64  # T_cor's MLP is a chord between knots this fraction of its finest Fourier band's period apart


def frame_motion(data, trajectory: TrajectoryCorrection | None, frame_time_s: torch.Tensor,
                 half_span_s: torch.Tensor, frame: torch.Tensor) -> FrameMotion:
    """The corrected rig's motion around frames captured at `frame_time_s` (n,) whose observations are at most
    `half_span_s` (n,) from it; `frame` (N,): each observation's frame. The corrected rig (the initial trajectory
    times `T_cor`; None = identity) is evaluated once per frame at its knots: the capture time, the span's ends and
    evenly between them (`KNOTS_PER_PERIOD` per period of T_cor's finest band), and every trajectory sample inside
    the span; an observation's motion is interpolated between them with the trajectory model (linear + SLERP).
    The initial trajectory and T_cor's per-sample residuals are linear between those samples, so this is
    `motion_within_frame` but for T_cor's smooth MLP part, taken as linear between close knots, at a few dozen
    trajectory evaluations per frame instead of two per observation."""
    t, half = frame_time_s, half_span_s
    n_even = 1
    if trajectory is not None and len(half):
        spacing_s = trajectory.finest_period_tau / KNOTS_PER_PERIOD / data.tau_per_s
        n_even = max(1, math.ceil(2 * float(half.max()) / spacing_s))
    even = t[:, None] + half[:, None] * torch.linspace(-1.0, 1.0, n_even + 1, device=t.device)
    samples = data.base_time_s
    first = torch.searchsorted(samples, (t - half).contiguous(), right=True)  # samples strictly inside the span
    count = torch.searchsorted(samples, (t + half).contiguous()) - first
    inner = first[:, None] + torch.arange(int(count.max().clamp(min=0)) if len(count) else 0, device=t.device)
    inner_s = torch.where(inner < (first + count)[:, None], samples[inner.clamp(max=len(samples) - 1)], t[:, None])
    knot_s = torch.cat([even, t[:, None], inner_s], 1).sort(dim=1).values
    n, k = knot_s.shape
    T = data.rig_at(knot_s.reshape(-1))
    T0 = data.rig_at(t)
    if trajectory is not None:
        T = T @ trajectory.T_rig_from_corrected(data.tau_of_time_s(knot_s.reshape(-1)))
        T0 = T0 @ trajectory.T_rig_from_corrected(data.tau_of_time_s(t))
    T = T.reshape(n, k, 4, 4)
    B = se3_torch.inverse(T[:, :-1]) @ T[:, 1:]  # body-frame motion from each knot to the next
    steps = torch.cat([B[..., :3, 3], se3_torch.so3_log(B[..., :3, :3].reshape(-1, 3, 3)).reshape(n, k - 1, 3)],
                      dim=-1)
    return FrameMotion(T0, knot_s - t[:, None], T[:, :-1], steps, frame)


def line_motion(data, trajectory: TrajectoryCorrection | None, frame_time_s: torch.Tensor,
                image: torch.Tensor) -> FrameMotion:
    """`frame_motion` over the readout of images `image` (N,: one per observation; `frame_time_s`: every
    image's capture time, (n_images,)): what moves a rolling-shutter camera's line to its time."""
    present, frame = torch.unique(image, return_inverse=True)
    return frame_motion(data, trajectory, frame_time_s[present], data.half_readout_s(data.image_sensor[present]),
                        frame)


def point_motion(data, trajectory: TrajectoryCorrection | None, scan: torch.Tensor) -> FrameMotion:
    """`frame_motion` over the spin of raw sweeps `scan` (N,: one per LiDAR ray): what places a ray at its time."""
    present, frame = torch.unique(scan, return_inverse=True)
    return frame_motion(data, trajectory, data.scan_time_s[present], data.scan_half_span_s[present], frame)


def sweep_motion(data, trajectory: TrajectoryCorrection | None, scan: torch.Tensor,
                 within_s: torch.Tensor) -> torch.Tensor:
    """(N, 4, 4) the motion that places each ray of raw sweeps `scan` (N,) at its time `within_s` (N,) after its
    sweep's stamp, on the corrected rig: `point_motion`. With `data.sweep_motion_window_s` > 0
    (`pose.sweep_motion_window_s`) it is the corrected rig's mean motion over the sweep's time +- that window (a
    constant velocity and rotation rate in the frame's body axes, `drivepose.temporal.mean_motion`'s model), which
    averages out the per-frame pose noise that the interpolation between neighbouring frames carries into a
    sweep; T_cor's gradient flows through the window's ends."""
    w = data.sweep_motion_window_s
    if w <= 0:
        return point_motion(data, trajectory, scan).at(within_s)
    present, frame = torch.unique(scan, return_inverse=True)
    t = data.scan_time_s[present]

    def corrected(t: torch.Tensor) -> torch.Tensor:
        T = data.rig_at(t)
        return T if trajectory is None else T @ trajectory.T_rig_from_corrected(data.tau_of_time_s(t))

    T_a, T_0, T_b = corrected(t - w), corrected(t), corrected(t + w)
    R_0 = T_0[:, :3, :3]
    velocity = (R_0.transpose(1, 2) @ (T_b[:, :3, 3] - T_a[:, :3, 3])[..., None])[..., 0] / (2 * w)
    rate = se3_torch.so3_log(T_a[:, :3, :3].transpose(1, 2) @ T_b[:, :3, :3]) / (2 * w)
    velocity, rate, T_0 = velocity[frame], rate[frame], T_0[frame]
    body = from_rotvec_translation(within_s[:, None] * rate, within_s[:, None] * velocity)  # T_0^-1 T(t + within)
    return T_0 @ body @ se3_torch.inverse(T_0)


def sweep_points(data, trajectory: TrajectoryCorrection | None, scan: torch.Tensor, within_s: torch.Tensor,
                 points_local: torch.Tensor) -> torch.Tensor:
    """(N, 3) `sweep_motion(...) . points_local`: rays placed at their sweep's stamp moved to their own time."""
    if data.sweep_motion_window_s <= 0:
        return point_motion(data, trajectory, scan).apply(within_s, points_local)
    M = sweep_motion(data, trajectory, scan, within_s)
    return (M[:, :3, :3] @ points_local[:, :, None])[:, :, 0] + M[:, :3, 3]


def motion_within_frame(data, trajectory: TrajectoryCorrection | None, frame_time_s: torch.Tensor,
                        within_s: torch.Tensor) -> torch.Tensor:
    """(N, 4, 4) the corrected rig's motion, in the local frame, from each frame's capture time `frame_time_s` to
    `within_s` later (N,: a rolling-shutter line, a LiDAR point): left-multiplied onto a sensor pose at the frame's
    time it gives the pose at the line's or the point's time. The corrected rig is the initial trajectory
    (`data.rig_at`) times `T_cor` (`trajectory`; None = identity), so a sweep is deskewed with the current
    trajectory, and T_cor's gradient flows through it. The definition, evaluated at each observation's own time:
    the stages use `frame_motion`, its per-frame interpolation, and the tests check one against the other."""
    t1 = frame_time_s + within_s
    T0, T1 = data.rig_at(frame_time_s), data.rig_at(t1)
    if trajectory is not None:
        T0 = T0 @ trajectory.T_rig_from_corrected(data.tau_of_time_s(frame_time_s))
        T1 = T1 @ trajectory.T_rig_from_corrected(data.tau_of_time_s(t1))
    return T1 @ se3_torch.inverse(T0)
