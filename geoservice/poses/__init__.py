"""The pose engine: SIFT features, matching, RANSAC PnP, outlier rules, GTSAM smoothing; its cache,
its batch build and its evaluation."""
