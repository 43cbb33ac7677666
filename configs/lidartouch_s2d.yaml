# LiDARTouch-S2D (paper, Table 3): Ma et al.'s sparse-to-dense network (ResNet-34, early fusion),
# trained the LiDARTouch way: PnP poses from the 4-beam LiDAR, photometric + masked LiDAR loss.
# Mono-scale networks overfit the LiDAR (metric only on its rows) unless the LiDAR supervision is
# dilated (paper, section 5): 2 iterations of a 10x10 dilation.
name: lidartouch-s2d-pnp-p-l4
model: {arch: s2d, num_layers: 34, min_depth: 0.1, max_depth: 100.0}
pose: {source: pnp, method: smoothed}
loss: {photometric: true, lidar: masked, lidar_space: depth, lidar_dilation: 10, smoothness: 0.001}
data: {height: 192, width: 640, beams: 4, source_offsets: [-1, 1], batch_size: 4}
optim: {lr: 1.0e-4, epochs: 30, schedule: paper}
