"""The neural-field library of drivepose: method-neutral, public, and shared by the rendering-based optimizers
(`moisst`, `soac`, `nerfacto`, third-party ones) and the novel-view-synthesis metrics (`psnr`, `ssim`, `lpips`).
What belongs to one method lives in its plugin package (SOAC's overlap grids, nerfacto's camera-only model);
plugins import this library, never each other.

One job per module:

- `config`: `FieldFitConfig` (any field fit) and `NerfConfig` (the two-stage run), in sections;
- `pose`: zero-initialised pose corrections (per-sensor extrinsic `E_cor`, per-subsequence trajectory `T_cor`);
- `encoding`: Fourier features and coarse-to-fine (BARF) level weights;
- `field`: the scene field (multi-resolution tri-planes + tiny MLP decoder) and the sky model;
- `occupancy`: a LiDAR occupancy grid and the ray march that finds where camera rays meet the surface;
- `render`, `proposal`: sample placement along rays (LiDAR-guided, or proposal-style) and volume compositing;
- `losses`: photometric, expected-depth and line-of-sight losses;
- `data`: one subsequence's images, masks, LiDAR rays and base poses, recentred for float32 work;
- `device`: `auto|cpu|cuda` resolution and the deterministic-algorithms context;
- `session`: what every optimizer run does around its work (seeding, CUDA peak-memory reset, determinism,
  checkpoint restore), peak memory, the whole-scene subsequence;
- `model`: `SubsequenceModel`, one subsequence's field + sky + `T_cor` and how camera / LiDAR rays render;
- `train`: `StageRunner`, the training loop of one field stage (schedules, rounds, divergence guard, resumable);
- `photometric`: the LiDAR-anchored photometric alignment of the camera extrinsics (no field);
- `acceptance`: the held-out test that keeps a result only if it beats its input;
- `stages`: `TwoStageRun` and `run_two_stages`, the orchestration of a two-stage optimizer run;
- `run_state`, `checkpoint`: what a run has done and the checkpoint a rerun resumes from;
- `workers`: the per-subsequence stages in worker processes;
- `result`, `output`: the output pose set and record of a run;
- `holdout`: one-frame-in-two hold-out split and full-image rendering (NVS metrics).

Everything but `config` imports torch: import these modules inside a plugin's methods, not at discovery time.
"""
