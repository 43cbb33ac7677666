"""KITTI raw and odometry drives on disk: frames, scans and their rings, calibration, OXTS, splits,
text formats, KITTI depth PNGs."""
