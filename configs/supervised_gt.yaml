# Table 5: supervised with the ground-truth depth (Lgt), the upper bound. Needs ground truth
# (KITTI depth PNGs, else the 64-beam scan is projected).
name: monodepth2l-supervised-gt
model: {arch: monodepth2l}
pose: {source: none}
loss: {supervised_gt: true, lidar: none, photometric: false}
