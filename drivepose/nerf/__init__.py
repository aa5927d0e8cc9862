"""Shared neural-field machinery for the rendering-based optimizers (MOISST, SOAC, nerfacto) and the
novel-view-synthesis metrics (psnr, ssim, lpips); plugins import it, never each other.

One job per module:

- `pose`: zero-initialised pose corrections (per-sensor extrinsic `E_cor`, per-subsequence trajectory `T_cor`);
- `encoding`: Fourier features and coarse-to-fine (BARF) level weights;
- `field`: the scene field (multi-resolution tri-planes + tiny MLP decoder) and the sky model;
- `occupancy`: a LiDAR occupancy grid and the ray march that finds where camera rays meet the surface;
- `render`: sample placement along rays and volume compositing;
- `losses`: photometric, expected-depth and line-of-sight losses;
- `data`: one subsequence's images, masks, LiDAR rays and base poses, recentred for float32 work;
- `device`: `auto|cpu|cuda` resolution and the deterministic-algorithms context;
- `session`: what every optimizer run does around its work (seeding, CUDA peak-memory reset, determinism,
  checkpoint restore), peak memory, the whole-scene subsequence;
- `config`: `NerfConfig`, the settings every plugin above subclasses;
- `model`: `SubsequenceModel`, one subsequence's field + sky + `T_cor` and how camera / LiDAR rays render;
- `train`: `StageRunner`, the training loop (schedules, calibration rounds, divergence guard, resumable state);
- `stages`, `output`, `checkpoint`: the two-stage run (calibration, then trajectory), the output pose set, and
  the checkpoints a rerun resumes from;
- `overlap`: per-camera visibility grids and the overlap matrix (SOAC);
- `proposal`, `camera_only`: proposal-style sampling and a camera-only model without LiDAR (nerfacto);
- `holdout`: one-frame-in-two hold-out split and full-image rendering (NVS metrics).

Everything imports torch: import these modules inside a plugin's methods, not at discovery time.
"""
