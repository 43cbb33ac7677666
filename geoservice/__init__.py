"""Geometry layer of lidartouch: KITTI readers, calibration, LiDAR, projection, poses.

This package depends on NumPy, OpenCV and GTSAM only (never on torch), so that it can be used
as a plain library by the learning module, the HTTP service and batch jobs alike. Its rooms:

- :mod:`geoservice.kitti`: KITTI raw and odometry drives on disk (frames, scans and their rings,
  calibration, OXTS, splits, text formats, depth PNGs);
- :mod:`geoservice.geometry`: rigid motions and the camera projection;
- :mod:`geoservice.depth`: the beams an N-beam LiDAR keeps, motion compensation, sparse depth in
  the image, classical completion, comparison with a reference, previews;
- :mod:`geoservice.poses`: the pose engine (SIFT features, matching, PnP, outlier rules, GTSAM
  smoothing), trajectories, the pose cache, its batch build and its evaluation;
- :mod:`geoservice.synth`: synthetic KITTI-format drives with exact ground truth.

At the top: ``types`` and ``errors`` (the contract between the layers) and the small helpers every
room uses (``fileio``, ``jsonio``, ``parallel``, ``allocator``).
"""
