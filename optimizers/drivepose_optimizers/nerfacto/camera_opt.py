"""Per-image pose corrections, nerfstudio's `CameraOptimizer` in mode SO3xR3 (nerfstudio/cameras/
camera_optimizers.py, `apply_to_raybundle`, which nerfacto applies to its training rays).

Each image k has a zero-initialised 6-vector (t_k, phi_k): metres and a rotation vector in radians, no units.
It acts in the *world* frame (here: the subsequence's local frame, a rigid copy of the world), about the camera
centre: a ray's origin becomes o + t_k and its direction exp(phi_k) d, so

    T_local_from_camera_new = [exp(phi_k) R | o + t_k]       for T_local_from_camera = [R | o].

The regulariser is nerfstudio's: trans_l2_penalty * mean_k |t_k| + rot_l2_penalty * mean_k |phi_k| (the norm,
not its square, despite the name).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from drivepose.geometry import se3
from drivepose.geometry.se3_torch import so3_exp


class ImagePoseCorrection(nn.Module):
    def __init__(self, n_images: int):
        super().__init__()
        self.params = nn.Parameter(torch.zeros(n_images, 6))  # (t_x, t_y, t_z, phi_x, phi_y, phi_z)

    def apply(self, T_local_from_camera: torch.Tensor, images: torch.Tensor | None = None) -> torch.Tensor:
        """Corrected T_local_from_camera (N, 4, 4) of the given images (all when `images` is None)."""
        p = self.params if images is None else self.params[images]
        T = T_local_from_camera.clone()
        T[:, :3, :3] = so3_exp(p[:, 3:]) @ T_local_from_camera[:, :3, :3]
        T[:, :3, 3] = T_local_from_camera[:, :3, 3] + p[:, :3]
        return T

    def regulariser(self, trans_penalty: float, rot_penalty: float) -> torch.Tensor:
        p = self.params
        return trans_penalty * torch.linalg.vector_norm(p[:, :3], dim=-1).mean() \
            + rot_penalty * torch.linalg.vector_norm(p[:, 3:], dim=-1).mean()

    def magnitudes(self) -> tuple[np.ndarray, np.ndarray]:
        """Per image: rotation (deg) and translation (cm) of the correction."""
        with torch.no_grad():
            p = self.params.detach().cpu().double()
        return (np.degrees(torch.linalg.vector_norm(p[:, 3:], dim=-1).numpy()),
                100.0 * torch.linalg.vector_norm(p[:, :3], dim=-1).numpy())


def apply_in_world(T_world_from_camera: np.ndarray, twists_local: np.ndarray,
                   T_world_from_local: np.ndarray) -> np.ndarray:
    """The same corrections applied to float64 world poses (N, 4, 4): a local-frame rotation exp(phi) about the
    camera centre is R_wl exp(phi) R_wl^T in the world, a local translation t is R_wl t."""
    T = np.array(T_world_from_camera, dtype=np.float64, copy=True)
    tw = np.asarray(twists_local, dtype=np.float64)
    R_wl = T_world_from_local[:3, :3]
    R_cor = se3.from_rotvec_translation(tw[:, 3:], np.zeros((len(tw), 3)))[:, :3, :3]
    T[:, :3, :3] = R_wl @ R_cor @ R_wl.T @ T[:, :3, :3]
    T[:, :3, 3] = T[:, :3, 3] + tw[:, :3] @ R_wl.T
    return se3.orthonormalize(T)
