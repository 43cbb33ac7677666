# The CPU recipe: LiDARTouch-Monodepth2-L that starts from the classical completion of its own 4-beam
# input (the "ground" ring interpolation, as a second LiDAR channel) and learns a bounded correction of
# it, at full resolution only (loss.scales 1: the coarser outputs' priors are not exact at the rings),
# with the LiDARTouch losses: photometric with PnP poses, and a masked LiDAR term that reads the
# filtered 4 beams of frames t-5..t+5 moved into frame t with the pose cache's smoothed poses (1.6x the
# 64-beam pixels of frame t's own, between its rings), while the network still sees frame t's own beams
# (one in-image ring held out of half the inputs). Sequence 07 is kept out of training and of
# checkpoint selection (best.pt is chosen on sequence 10), to judge the model on a drive it never saw.
# Measured choices and what they reach: docs/training.md#the-cpu-recipe-accumulated-lidar-targets
# (without the accumulated targets: --set data.accumulate=null --set loss.lidar_target=input)
# lidartouch train --config configs/cpu_recipe.yaml --data-root ../shared/data --out RUN
name: cpu-recipe
model: {arch: monodepth2l, num_layers: 18, min_depth: 0.1, max_depth: 100.0, prior: ground, prior_bound: 0.5}
pose: {source: pnp, method: smoothed}
loss: {photometric: true, lidar: masked, lidar_space: depth, lidar_target: accumulated, smoothness: 0.001, scales: 1}
data:
  height: 96
  width: 320
  beams: 4
  source_offsets: [-1, 1]
  batch_size: 4
  holdout_ring_prob: 0.5
  accumulate: [5, 5]
  # the filters the recipe was measured with (the points' default adds edge: docs/training.md)
  accumulate_filters: [occlusion, own_conflict, moving]
  train_drives:
    - kitti_raw/2011_09_26/2011_09_26_drive_0009_sync
    - kitti_odometry/sequences/05
    - kitti_odometry/sequences/06
    - kitti_odometry/sequences/08
    - kitti_odometry/sequences/09
  val_drives:
    - kitti_odometry/sequences/10
optim: {lr: 1.0e-4, epochs: 1000, schedule: paper}
# fp32 on every CPU, so that a run on one with AMX (where precision auto means bf16) takes the steps
# the 2-core AVX2 CPU of the 60-minute goal takes; 40 minutes of steps leave the rest of the hour to
# the pose caches, the frame cache with its accumulated targets and the last validation.
run: {time_budget_s: 2400, checkpoint_every: 100, precision: fp32}
