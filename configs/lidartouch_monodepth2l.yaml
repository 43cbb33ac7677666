# LiDARTouch-Monodepth2-L (paper, Table 5 first row): PnP poses from the 4-beam LiDAR,
# photometric loss + masked LiDAR loss (P+L4). Everything not listed takes its default (learn/config.py).
name: lidartouch-monodepth2l-pnp-p-l4
model: {arch: monodepth2l, num_layers: 18, min_depth: 0.1, max_depth: 100.0}
pose: {source: pnp, method: smoothed}
loss: {photometric: true, lidar: masked, lidar_space: depth, smoothness: 0.001}
data: {height: 192, width: 640, beams: 4, source_offsets: [-1, 1], batch_size: 4}
optim: {lr: 1.0e-4, epochs: 30, schedule: paper}
