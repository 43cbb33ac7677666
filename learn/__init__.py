"""Learning layer of lidartouch (PyTorch), in rooms:

- :mod:`learn.data`: datasets, the frame cache, augmentation, batches, splits, ground truth;
- :mod:`learn.networks`: the depth networks (their registry) and the pose network;
- :mod:`learn.losses`: the pure math of the losses (photometric, SSIM, LiDAR, smoothness, IMU);
- :mod:`learn.training`: the loop (trainer) with its checkpointer, validator, schedule and step
  pieces, the objective of a step, DDP, the run's logs;
- :mod:`learn.evaluation`: Eigen metrics, CDR, the evaluation of a drive or a split;
- :mod:`learn.deploy`: inference at an image's own size, the ONNX export, int8.

At the top: ``config`` (typed configs), ``checkpoint`` (what a checkpoint holds), ``precision``
(autocast), ``warping`` (a source view warped into the target, and the pose network's pose vectors).
The HTTP pose source that a training may read from is :mod:`api.client.poses` (a
:class:`learn.data.pose_source.PoseSource`).
"""
