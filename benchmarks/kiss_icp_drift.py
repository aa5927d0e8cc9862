"""Where KISS-ICP's drift on the synthetic scenes comes from: data, ICP, or the anchoring.

```
.venv/bin/python benchmarks/kiss_icp_drift.py --preset default --seeds 0 1 2
.venv/bin/python benchmarks/kiss_icp_drift.py --preset tiny --seeds 0 --voxel-sizes 1.0 0.5 0.25
```
For each seed (scene cached as by `kiss_icp_accuracy.py`) and each subsequence, against `ground_truth` (read here
only, for the diagnosis):
1. data check: the scans, placed with the ground-truth LiDAR poses, against the exported mesh
   (`synthetic/mesh.ply`, open3d `RaycastingScene.compute_distance`): median / 99th percentile distance. A scan
   that does not sit on the mesh would mean a frame, timestamp or extrinsic mistake in the data, not in the ICP.
2. the step error of each odometry: per pair of consecutive scans, `inv(gt step) @ odometry step` as a body-frame
   translation (x forward, y left, z up; cm) and rotation vector (roll, pitch, yaw; deg): mean (the bias that
   accumulates into drift) and RMS; and the drift after one subsequence (end pose of the odometry started at the
   ground-truth first pose, cm / deg). Odometries: KISS-ICP with its defaults and with each `--voxel-sizes`
   (through the same `drivepose.odometry.kiss_icp_odometry` the optimizer uses), and open3d point-to-plane
   frame-to-frame ICP started at the *true* motion: on the scene's scans; onto a target re-rendered from the mesh
   at the true pose with `--dense-beams` beams (same layout otherwise); and with both scans re-rendered so. If the
   bias goes away with the dense target, it comes from registering two scans with the same sparse beam pattern.
   Last, KISS-ICP (defaults) on scans re-rendered with `--dense-beams` beams: what a denser LiDAR would give.
3. the injected error of `original` over the same subsequence (its step error and end drift) for scale.
Prints markdown tables; writes `<out>/kiss_icp_drift_<preset>.json`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy_harness import synthetic_scene  # noqa: E402


def step_errors(T_est: np.ndarray, T_gt: np.ndarray) -> dict:
    """Body-frame step errors of `T_est` against `T_gt` (both (N, 4, 4) world-from-sensor at the same times)."""
    from drivepose.geometry import se3

    d_est = se3.inverse(T_est[:-1]) @ T_est[1:]
    d_gt = se3.inverse(T_gt[:-1]) @ T_gt[1:]
    E = se3.inverse(d_gt) @ d_est
    trans_cm = 100 * E[:, :3, 3]
    rot_deg = np.degrees(Rotation.from_matrix(E[:, :3, :3]).as_rotvec())
    # drift over the piece: start at the true first pose, chain the estimated steps
    T_end = T_gt[0] @ se3.inverse(T_est[0]) @ T_est[-1]
    end_r, end_t = se3.relative_error(T_end, T_gt[-1])
    return {"trans_mean_cm": trans_cm.mean(0).tolist(), "trans_rms_cm": np.sqrt((trans_cm ** 2).mean(0)).tolist(),
            "rot_mean_deg": rot_deg.mean(0).tolist(), "rot_rms_deg": np.sqrt((rot_deg ** 2).mean(0)).tolist(),
            "end_drift_cm": float(100 * end_t), "end_drift_deg": float(end_r), "steps": int(len(E))}


def mesh_check(scene, lidar: str, index: np.ndarray, T_world_from_lidar: np.ndarray, mesh_path: Path) -> dict:
    import open3d as o3d

    mesh = o3d.t.io.read_triangle_mesh(str(mesh_path))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    d = []
    for k, i in enumerate(index):
        p = scene.load_points(lidar, int(i))[:, :3].astype(np.float64)
        w = p @ T_world_from_lidar[k, :3, :3].T + T_world_from_lidar[k, :3, 3]
        d.append(rc.compute_distance(o3d.core.Tensor(w.astype(np.float32))).numpy())
    d = np.concatenate(d)
    return {"median_mm": float(1000 * np.median(d)), "p99_mm": float(1000 * np.percentile(d, 99)),
            "points": int(len(d))}


class MeshLidar:
    """Re-renders a scan from the exported (static) mesh at a given pose with any beam count (open3d ray casting;
    the same beam layout as the synthetic adapter's LiDAR)."""

    def __init__(self, mesh_path: Path, min_elevation_deg: float, max_elevation_deg: float, max_range_m: float):
        import open3d as o3d

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.io.read_triangle_mesh(str(mesh_path)))
        self.elevation = (min_elevation_deg, max_elevation_deg)
        self.max_range_m = max_range_m

    def scan(self, T_world_from_lidar: np.ndarray, beams: int, azimuth_steps: int) -> np.ndarray:
        import open3d as o3d
        from drivepose_adapters.synthetic.render import LIDAR_MIN_RANGE_M, lidar_directions

        d = lidar_directions(beams, azimuth_steps, *self.elevation)
        d_world = d @ T_world_from_lidar[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T_world_from_lidar[:3, 3], d_world.shape), d_world], axis=1)
        t = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        keep = np.isfinite(t) & (t >= LIDAR_MIN_RANGE_M) & (t <= self.max_range_m)
        return d[keep] * t[keep, None]


def open3d_icp(source, target, T_gt: np.ndarray) -> np.ndarray:
    """Frame-to-frame point-to-plane ICP (scan k onto scan k-1), each step started at the true motion; the chained
    poses. `source(k)` / `target(k)` give scan k's points (N, 3) in the LiDAR frame."""
    import open3d as o3d

    from drivepose.geometry import se3

    def cloud(points):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        return pc

    out = [T_gt[0]]
    for k in range(1, len(T_gt)):
        guess = se3.inverse(T_gt[k - 1]) @ T_gt[k]  # prev_from_cur
        reg = o3d.pipelines.registration.registration_icp(
            cloud(source(k)), cloud(target(k - 1)), 0.5, guess,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100))
        out.append(out[-1] @ np.asarray(reg.transformation))
    return np.stack(out)


def fmt(v, n=2) -> str:
    return " / ".join(f"{x:+.{n}f}" for x in v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--voxel-sizes", type=float, nargs="*", default=[0.5],
                    help="KISS-ICP voxel sizes (m) to try besides its default (max_range / 100)")
    ap.add_argument("--no-open3d", action="store_true", help="skip the open3d ICP started at the true motion")
    ap.add_argument("--dense-beams", type=int, default=128,
                    help="beams of the re-rendered dense scans of the open3d rows (0: no such rows)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/drivepose-bench-results"))
    ap.add_argument("--scenes", type=Path, default=Path("/tmp/drivepose-bench-scenes"))
    args = ap.parse_args(argv)

    from drivepose.config import build_config
    from drivepose.format.v1 import open_scene
    from drivepose.odometry import kiss_icp_odometry
    from drivepose_adapters.synthetic import SyntheticAdapter
    from drivepose_adapters.synthetic.config import resolve

    args.out.mkdir(parents=True, exist_ok=True)
    results, rows = [], []
    for seed in args.seeds:
        path = synthetic_scene(args.scenes, args.preset, seed)
        scene = open_scene(path)
        sc = resolve(build_config(SyntheticAdapter.Config, {"preset": args.preset, "seed": seed}, []))
        mesh_lidar = MeshLidar(path / "synthetic" / "mesh.ply", sc.lidar_min_elevation_deg,
                               sc.lidar_max_elevation_deg, sc.lidar_max_range_m)
        gt, orig = scene.pose_set("ground_truth"), scene.pose_set("original")
        lidar = gt.reference_sensor
        lidar_t = scene.frames(lidar).timestamps_ns
        for sub in scene.subsequences():
            index = np.flatnonzero(sub.contains(lidar_t))
            t = lidar_t[index]
            T_gt = gt.T_world_from_sensor(lidar, t)
            entry = {"seed": seed, "subsequence": sub.id, "scans": int(len(index)),
                     "length_m": float(sub.length_m),
                     "mesh": mesh_check(scene, lidar, index, T_gt, path / "synthetic" / "mesh.ply"),
                     "odometry": {}}
            entry["odometry"]["original (injected error)"] = step_errors(
                orig.T_world_from_sensor(lidar, t, outside="clamp"), T_gt)
            for voxel in [None, *args.voxel_sizes]:
                name = "kiss-icp default" if voxel is None else f"kiss-icp voxel {voxel:g} m"
                T = kiss_icp_odometry((scene.load_points(lidar, int(i)) for i in index), t, voxel_size_m=voxel,
                                      max_threads=1)
                entry["odometry"][name] = step_errors(T, T_gt)
            if not args.no_open3d:
                def scene_scan(k):
                    return scene.load_points(lidar, int(index[k]))[:, :3]

                def dense_scan(k):
                    return mesh_lidar.scan(T_gt[k], args.dense_beams, sc.lidar_azimuth_steps)

                entry["odometry"]["open3d p2plane from true motion"] = step_errors(
                    open3d_icp(scene_scan, scene_scan, T_gt), T_gt)
                if args.dense_beams:
                    entry["odometry"][f"open3d, onto a {args.dense_beams}-beam re-render"] = step_errors(
                        open3d_icp(scene_scan, dense_scan, T_gt), T_gt)
                    entry["odometry"][f"open3d, {args.dense_beams} beams both"] = step_errors(
                        open3d_icp(dense_scan, dense_scan, T_gt), T_gt)
            if args.dense_beams:
                T = kiss_icp_odometry((mesh_lidar.scan(T, args.dense_beams, sc.lidar_azimuth_steps) for T in T_gt), t,
                                      max_threads=1)
                entry["odometry"][f"kiss-icp default, {args.dense_beams}-beam re-renders"] = step_errors(T, T_gt)
            results.append(entry)
            m = entry["mesh"]
            for name, e in entry["odometry"].items():
                rows.append(f"| {seed} | {sub.id} | {m['median_mm']:.2f} / {m['p99_mm']:.1f} | {name} | "
                            f"{fmt(e['trans_mean_cm'])} | {fmt(e['rot_mean_deg'], 3)} | "
                            f"{fmt(e['trans_rms_cm'])} | {fmt(e['rot_rms_deg'], 3)} | "
                            f"{e['end_drift_cm']:.1f} / {e['end_drift_deg']:.2f} |")
                print(rows[-1], flush=True)
    print(f"\npreset {args.preset}, seeds {args.seeds}")
    print("| seed | sub | scan-to-mesh mm (median / p99) | odometry | step error mean x/y/z cm | step error mean "
          "roll/pitch/yaw deg | step RMS x/y/z cm | step RMS roll/pitch/yaw deg | drift at the end cm / deg |\n"
          "|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    (args.out / f"kiss_icp_drift_{args.preset}.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
