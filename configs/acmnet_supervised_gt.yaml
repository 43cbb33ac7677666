# Table 3 upper bound: ACMNet supervised with the ground-truth depth (Lgt). Needs ground truth
# (KITTI depth PNGs, else the 64-beam scan is projected).
name: acmnet-supervised-gt
model: {arch: acmnet}
pose: {source: none}
loss: {supervised_gt: true, lidar: none, photometric: false}
