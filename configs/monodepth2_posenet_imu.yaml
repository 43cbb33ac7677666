# The camera-only metric baseline of the paper: Monodepth2 with a pose network and IMU supervision.
# The IMU ablation comes from the official LiDARTouch code, so its pose-network output scale (0.1) is
# used: with Monodepth2's 0.01 the IMU term barely moves the translation (0.008 m after 200 steps
# against 1 m of OXTS motion on the synthetic drive) and depth stays at the near-zero start.
name: monodepth2-posenet-imu
model: {arch: monodepth2}
pose: {source: posenet, output_scale: 0.1}
loss: {photometric: true, lidar: none, imu: 0.05}
