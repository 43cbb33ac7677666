# LiDARTouch-SAN (paper, Table 3): PackNet-SAN's sparse auxiliary network on a Monodepth2 (ResNet-18)
# image network, trained the LiDARTouch way: PnP poses from the 4-beam LiDAR, photometric + masked
# LiDAR loss, the LiDAR supervision dilated (2 iterations of a 10x10 dilation) as for the other
# depth-completion networks.
name: lidartouch-san-pnp-p-l4
model: {arch: san, num_layers: 18, min_depth: 0.1, max_depth: 100.0}
pose: {source: pnp, method: smoothed}
loss: {photometric: true, lidar: masked, lidar_space: depth, lidar_dilation: 10, smoothness: 0.001}
data: {height: 192, width: 640, beams: 4, source_offsets: [-1, 1], batch_size: 4}
optim: {lr: 1.0e-4, epochs: 30, schedule: paper}
