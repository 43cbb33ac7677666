"""Geometry layer of lidartouch: KITTI readers, calibration, LiDAR, projection, poses.

This package depends on NumPy, OpenCV and GTSAM only (never on torch), so that it can be used
as a plain library by the learning module, the HTTP service and batch jobs alike.
"""
