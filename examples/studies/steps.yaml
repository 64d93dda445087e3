# Every adaptive controller on both built-in rooms, five normalized steps, five seeds:
#   anc sweep examples/studies/steps.yaml --out results/study-steps
#   anc sweep report results/study-steps
axes:
  paths: [room, room-far]
  algorithm: [dc_fxlms, c_fxlms, inverse_fxlms, decnet_lms]
  mu: [0.01, 0.04, 0.16, 0.32, 0.64]
  seed: [0, 1, 2, 3, 4]
fixed:
  normalized: true
  noise: white
  seconds: 20
  frame_size: 1
