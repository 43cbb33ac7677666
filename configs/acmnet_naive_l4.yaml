# Table 3 ablation: ACMNet with the LiDAR alone (L4, "naive self-supervision": no photometric term,
# no poses). The paper shows it failing (d1 0.057): the network is only told the depth where the
# 4 beams are.
name: acmnet-naive-l4
model: {arch: acmnet}
pose: {source: none}
loss: {photometric: false, lidar: naive}
