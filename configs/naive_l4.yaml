# Table 5: LiDAR only (L4, "naive self-supervision"): no photometric term, no poses needed.
name: monodepth2l-naive-l4
model: {arch: monodepth2l}
pose: {source: none}
loss: {photometric: false, lidar: naive}
