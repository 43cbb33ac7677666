# The camera-only metric baseline of the paper: Monodepth2 with a pose network and IMU supervision.
name: monodepth2-posenet-imu
model: {arch: monodepth2}
pose: {source: posenet}
loss: {photometric: true, lidar: none, imu: 0.05}
