# Table 5: pose network, photometric + masked LiDAR loss (P+L4).
name: monodepth2l-posenet-p-l4
model: {arch: monodepth2l}
pose: {source: posenet, output_scale: 0.01}
loss: {photometric: true, lidar: masked}
