# The CPU recipe of issue 24: LiDARTouch-Monodepth2-L that starts from the classical completion of its
# own 4-beam input (the "ground" ring interpolation, as a second LiDAR channel) and learns a bounded
# correction of it, with the LiDARTouch losses only (photometric with PnP poses + masked 4-beam LiDAR;
# one ring held out of the input of half the samples supervises how depth goes on between rings).
# lidartouch train --config configs/cpu_recipe.yaml --data-root ../shared/data --out RUN
name: cpu-recipe
model: {arch: monodepth2l, num_layers: 18, min_depth: 0.1, max_depth: 100.0, prior: ground, prior_bound: 0.5}
pose: {source: pnp, method: smoothed}
loss: {photometric: true, lidar: masked, lidar_space: depth, smoothness: 0.001}
data:
  height: 96
  width: 320
  beams: 4
  source_offsets: [-1, 1]
  batch_size: 4
  holdout_ring_prob: 0.5
  train_drives:
    - kitti_raw/2011_09_26/2011_09_26_drive_0009_sync
    - kitti_odometry/sequences/05
    - kitti_odometry/sequences/06
    - kitti_odometry/sequences/07
    - kitti_odometry/sequences/08
    - kitti_odometry/sequences/09
  val_drives:
    - kitti_odometry/sequences/10
optim: {lr: 1.0e-4, epochs: 1000, schedule: paper}
run: {time_budget_s: 3000, checkpoint_every: 100}
