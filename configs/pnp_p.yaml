# Table 5: PnP poses, photometric loss only (P). The PnP scale trick (*) divides the translation
# by 10 in training and multiplies the depth by 10 at inference.
name: monodepth2l-pnp-p
model: {arch: monodepth2l}
pose: {source: pnp, method: smoothed, translation_scale: 0.1}
loss: {photometric: true, lidar: none}
