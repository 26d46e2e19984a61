# The shipped point-cloud model (pretrained_pointcloud): the model of faust_r_points_teacher.yaml
# (run that chain first; its last checkpoint is this run's start) distilled for 750 more steps from
# the hybrid mesh model (pretrained: 1.46 on the FAUST_r test pairs, against 1.56 for faust_r, the
# first teacher). Everything else as in faust_r_points_teacher.yaml. No ground truth: both teachers are
# unsupervised. The same 750 steps with faust_r as the teacher are the control (benchmarks/RESULTS.md).
name: faust_r_points_hybrid_teacher
seed: 0
out: runs/faust_r_points_hybrid_teacher
threads: 1
validate_before: true
init: runs/faust_r_points_teacher/last.ckpt
data:
  dataset: ../shared/data/FAUST_r
  train: {start: 0, stop: 80, format: "tr_reg_{:03d}"}
  val: {start: 80, stop: 100, format: "tr_reg_{:03d}"}
  n_val_pairs: 20
  val_points: 1000
  k_eig: 128
  input: wks
  n_wks: 128
  augment: {rotation: up, up_axis: y, scale: 0.1}
  shapes_as: pointcloud
  cloud_neighbors: 10
  discretizations: [decimate+pointcloud]
  teacher: pretrained                   # the hybrid mesh model (faust_r_hybrid.yaml)
  num_workers: 2
model:
  network: diffusionnet
  width: 128
  n_blocks: 4
  out_channels: 256
  dropout: false
  k: 128
  lam: 1.0e-3
  mask: resolvent
  w_bij: 1.0
  w_orth: 1.0
  w_lap: 0.0
  w_couple: 1.0
  w_refine: 10.0
  refine_with: teacher
  refine_weight: 3.0
  n_refine: 1000
  tau: 0.07
  n_soft: 500
  lr: 3.0e-4
  scheduler: cosine
  lr_min_factor: 0.05
trainer:
  max_steps: 750
  gradient_clip_val: 1.0e+4
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 50
