"""Ray casting (open3d `RaycastingScene`): anti-aliased camera images and LiDAR sweeps.

A static scene holds the street; moving cars, when there are any, go into a small second scene built per frame,
and each ray keeps the nearer of the two hits. Shadows are cast by the static scene only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivepose.geometry.camera import CameraModel

from .shading import Shader

SHADOW_OFFSET_M = 0.01
LIDAR_MIN_RANGE_M = 0.5


class MeshScene:
    """A triangle soup in an open3d raycasting scene, with per-vertex local coordinates and per-face object ids."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, local: np.ndarray, face_object: np.ndarray):
        import open3d as o3d

        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.local = np.asarray(local, np.float64)
        self.face_object = np.asarray(face_object, np.int64)
        self._o3d = o3d
        self._face_local = None
        self.scene = o3d.t.geometry.RaycastingScene()
        if len(self.faces):
            self.scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                     o3d.core.Tensor(self.faces.astype(np.uint32)))

    def _rays(self, origins: np.ndarray, directions: np.ndarray):
        o = np.broadcast_to(origins, directions.shape)
        return self._o3d.core.Tensor(np.concatenate([o, directions], axis=-1).astype(np.float32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        if not len(self.faces):
            n = len(directions)
            return {"t_hit": np.full(n, np.inf, np.float32), "primitive_ids": np.zeros(n, np.uint32),
                    "primitive_uvs": np.zeros((n, 2), np.float32), "primitive_normals": np.zeros((n, 3), np.float32)}
        out = self.scene.cast_rays(self._rays(origins, directions))
        return {k: out[k].numpy() for k in ("t_hit", "primitive_ids", "primitive_uvs", "primitive_normals")}

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        if not len(self.faces) or not len(directions):
            return np.zeros(len(directions), bool)
        return self.scene.test_occlusions(self._rays(origins, directions)).numpy().astype(bool)

    def local_at(self, prim: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Barycentric interpolation of local coordinates: p = (1 - u - v) p0 + u p1 + v p2 (open3d's order)."""
        if self._face_local is None:
            tri = self.local[self.faces]  # (F, 3 vertices, 3)
            self._face_local = np.concatenate([tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]],
                                              axis=1).astype(np.float32)
        g = self._face_local[prim]
        return g[:, 0:3] + uv[:, 0:1] * g[:, 3:6] + uv[:, 1:2] * g[:, 6:9]


@dataclass
class Hits:
    t: np.ndarray  # (N,) ray parameter (inf = miss), in units of the direction's length
    hit: np.ndarray  # (N,) bool
    obj: np.ndarray  # (N_hit,) object ids
    local: np.ndarray  # (N_hit, 3)
    points: np.ndarray  # (N_hit, 3) world
    normals: np.ndarray  # (N_hit, 3) unit, facing the ray origin


class Renderer:
    def __init__(self, static: MeshScene, shader: Shader, shadows: bool = True):
        self.static = static
        self.shader = shader
        self.shadows = shadows

    def intersect(self, origin: np.ndarray, directions: np.ndarray, dynamic: MeshScene | None = None) -> Hits:
        """Nearest hits of rays `origin + t * directions` with the static scene and `dynamic`; shading inputs are
        float32 (textures need no more), `t` keeps open3d's float32 precision."""
        res = self.static.cast(origin, directions)
        t = res["t_hit"]
        src = None
        if dynamic is not None and len(dynamic.faces):
            dres = dynamic.cast(origin, directions)
            src = dres["t_hit"] < t
            t = np.where(src, dres["t_hit"], t)
        hit = np.isfinite(t)
        idx = np.flatnonzero(hit)
        n = len(idx)
        obj = np.empty(n, np.int64)
        local = np.empty((n, 3), np.float32)
        normals = np.empty((n, 3), np.float32)
        parts = [(self.static, res, None if src is None else ~src[idx])]
        if src is not None:
            parts.append((dynamic, dres, src[idx]))
        for scene, r, sel in parts:
            rows = idx if sel is None else idx[sel]
            if not len(rows):
                continue
            prim = r["primitive_ids"][rows].astype(np.int64)
            o = scene.face_object[prim]
            lc = scene.local_at(prim, r["primitive_uvs"][rows])
            nm = r["primitive_normals"][rows]
            if sel is None:
                obj, local, normals = o, lc, nm
            else:
                obj[sel], local[sel], normals[sel] = o, lc, nm
        d = directions[idx].astype(np.float32)
        points = (origin.astype(np.float32) + t[idx, None] * d)
        flip = np.einsum("ij,ij->i", normals, d) > 0
        normals[flip] *= -1
        return Hits(t, hit, obj, local, points, normals)

    def radiance(self, hits: Hits, directions: np.ndarray) -> np.ndarray:
        """(N, 3) colour of every ray: shaded surfaces, sky where nothing is hit."""
        rgb = np.empty((len(directions), 3), np.float32)
        miss = ~hits.hit
        rgb[miss] = self.shader.sky(directions[miss])
        if hits.hit.any():
            albedo, _ = self.shader.albedo(hits.obj, hits.local, hits.points)
            lit = np.ones(len(hits.obj))
            if self.shadows:
                facing = hits.normals @ self.shader.sun > 0
                origins = hits.points[facing] + SHADOW_OFFSET_M * hits.normals[facing]
                lit[facing] = ~self.static.occluded(origins, np.broadcast_to(self.shader.sun, origins.shape))
            rgb[hits.hit] = self.shader.shade(albedo, hits.normals, lit)
        return rgb

    def render_camera(self, rays_camera: np.ndarray, samples: int, T_world_from_camera: np.ndarray,
                      dynamic: MeshScene | None = None) -> np.ndarray:
        """(H, W, 3) uint8 image; `rays_camera` (H, S, W, S, 3) are sub-pixel ray directions in the camera frame."""
        H, S, Wd = rays_camera.shape[0], rays_camera.shape[1], rays_camera.shape[2]
        R, origin = T_world_from_camera[:3, :3], T_world_from_camera[:3, 3]
        dirs = (rays_camera.reshape(-1, 3) @ R.T).astype(np.float32)
        rgb = self.radiance(self.intersect(origin, dirs, dynamic), dirs)
        img = rgb.reshape(H, S, Wd, S, 3).mean(axis=(1, 3))
        return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)

    def render_lidar(self, directions_lidar: np.ndarray, T_world_from_lidar: np.ndarray, max_range_m: float,
                     dynamic: MeshScene | None = None, noise_m: float = 0.0,
                     rng: np.random.Generator | None = None) -> np.ndarray:
        """(N, 4) float32 points (x, y, z, intensity) in the LiDAR frame; unit `directions_lidar` (M, 3)."""
        R, origin = T_world_from_lidar[:3, :3], T_world_from_lidar[:3, 3]
        dirs = directions_lidar @ R.T
        hits = self.intersect(origin, dirs, dynamic)
        r = hits.t[hits.hit].astype(np.float64)
        _, refl = self.shader.albedo(hits.obj, hits.local, hits.points)
        cos = np.abs(np.einsum("ij,ij->i", hits.normals, dirs[hits.hit]))
        intensity = refl * (0.2 + 0.8 * cos)
        if noise_m > 0:
            r = r + rng.normal(0.0, noise_m, len(r))
        keep = (r >= LIDAR_MIN_RANGE_M) & (r <= max_range_m)
        xyz = directions_lidar[hits.hit][keep] * r[keep, None]
        return np.concatenate([xyz, intensity[keep, None]], axis=1).astype(np.float32)


def camera_rays(camera: CameraModel, samples: int) -> np.ndarray:
    """(H, S, W, S, 3) unit-z ray directions of an S x S grid of sub-pixel samples per pixel (camera frame)."""
    H, Wd, S = camera.height, camera.width, samples
    offsets = (np.arange(S) + 0.5) / S - 0.5
    v = np.arange(H)[:, None, None, None] + offsets[None, :, None, None]
    u = np.arange(Wd)[None, None, :, None] + offsets[None, None, None, :]
    uv = np.stack(np.broadcast_arrays(u, v), axis=-1).reshape(-1, 2)
    return camera.unproject(uv).reshape(H, S, Wd, S, 3)


def lidar_directions(beams: int, azimuth_steps: int, min_elevation_deg: float, max_elevation_deg: float) -> np.ndarray:
    """(azimuth_steps * beams, 3) unit directions, ordered by azimuth (one firing = all beams), then beam."""
    el = np.radians(np.linspace(min_elevation_deg, max_elevation_deg, beams)) if beams > 1 else \
        np.radians([0.5 * (min_elevation_deg + max_elevation_deg)])
    az = 2 * np.pi * np.arange(azimuth_steps) / azimuth_steps
    A, E = np.meshgrid(az, el, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
