"""Running independent jobs side by side: executors (sequential, a local process pool, Ray) and the relay that
shows a worker's progress in the parent's display. Used by `bench` (optimizer and metric jobs) and by the
neural-field optimizers (one subsequence per worker process)."""
