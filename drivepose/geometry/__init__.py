"""Geometry: SE(3) in numpy (`se3`) and torch (`se3_torch`), camera models, pose interpolation."""
