"""Seeing poses and calibration: LiDAR points projected into camera images (`project`, numpy only), PNG figures of
those overlays and of per-frame pose errors (`plot`, matplotlib: `pip install 'drivepose[plots]'`) and a Rerun
recording of the drive under several pose sets (`rerun_view`, rerun-sdk: `pip install 'drivepose[view]'`).
The optional packages are imported inside the functions that need them."""
