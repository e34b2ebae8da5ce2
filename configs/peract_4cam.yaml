# PerAct baseline of Table 1 with PerAct's four input cameras: front, left/right shoulder and wrist all fused into the voxel
# grid (the demos must be recorded with these cameras: `mg generate-demos --config configs/peract_4cam.yaml`, or `mg train`
# makes them). Otherwise as configs/peract.yaml: every world-model weight 0, so no Gaussians are regressed or rendered.
name: peract_4cam
data:
  input_cameras: [front, left_shoulder, right_shoulder, wrist]
loss:
  geo: 0.0
  sem: 0.0
  dyna: 0.0
