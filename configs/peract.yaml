# PerAct baseline of Table 1: the same voxel encoder + PerceiverIO policy, front camera only, no rendering losses
# (every world-model weight 0, so the Gaussian regressor, deformation predictor and renderer are never run).
# Everything else keeps the paper's settings (configs/manigaussian.yaml).
name: peract
loss:
  geo: 0.0
  sem: 0.0
  dyna: 0.0
