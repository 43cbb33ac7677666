# Table 5: pose network, photometric + masked LiDAR + IMU (P+L4+imu).
name: monodepth2l-posenet-p-l4-imu
model: {arch: monodepth2l}
pose: {source: posenet}
loss: {photometric: true, lidar: masked, imu: 0.05}
