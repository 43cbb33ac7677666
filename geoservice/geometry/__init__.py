"""Rigid motions (SE(3)) and the camera projection: NumPy in, NumPy out."""
