"""Synthetic KITTI-format drives with exact ground truth (procedural street, ray cast)."""
