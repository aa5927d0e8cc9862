"""Evaluation of pose sets: running metric plugins with cached, resumable results, and comparing trajectories."""
