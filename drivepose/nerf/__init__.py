"""Shared neural-field machinery for the rendering-based optimizers (MOISST, SOAC, ...).

One job per module:

- `pose`: zero-initialised pose corrections (per-sensor extrinsic `E_cor`, per-subsequence trajectory `T_cor`);
- `encoding`: Fourier features and coarse-to-fine (BARF) level weights;
- `field`: the scene field (multi-resolution tri-planes + tiny MLP decoder) and the sky model;
- `occupancy`: a LiDAR occupancy grid and the ray march that finds where camera rays meet the surface;
- `render`: sample placement along rays and volume compositing;
- `losses`: photometric, expected-depth and line-of-sight losses;
- `data`: one subsequence's images, masks, LiDAR rays and base poses, recentred for float32 work;
- `device`: `auto|cpu|cuda` resolution.

Everything imports torch: import these modules inside a plugin's methods, not at discovery time.
"""
