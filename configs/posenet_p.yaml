# Table 5: pose network, photometric loss only (P): depth up to an unknown scale.
name: monodepth2l-posenet-p
model: {arch: monodepth2l}
pose: {source: posenet}
loss: {photometric: true, lidar: none}
