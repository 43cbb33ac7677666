# Table 5: pose network, photometric loss + IMU translation magnitude (P+imu).
name: monodepth2l-posenet-p-imu
model: {arch: monodepth2l}
pose: {source: posenet}
loss: {photometric: true, lidar: none, imu: 0.05}
