# The point-cloud model before its last stage (faust_r_points_hybrid_teacher.yaml, which gives the
# shipped pretrained_pointcloud): the model of faust_r_points_dec.yaml (run that chain first; its
# last checkpoint is this run's start) fine-tuned for 2000 steps with a teacher. The mesh model
# (faust_r) reads each training shape's mesh (for a decimated cloud, the decimated mesh), and the
# refinement term (weight 10) pulls the point-cloud model's maps towards
# those maps refined with the teacher's features of the same points (data.teacher,
# model.refine_with: teacher). No ground truth: the teacher is the unsupervised mesh model.
# refine_weight 3 was chosen on training pairs, where the teacher-refined maps measured 2.02
# against 3.77 for the point-cloud network alone; weight and length on training pairs
# (benchmarks/RESULTS.md).
name: faust_r_points_teacher
seed: 0
out: runs/faust_r_points_teacher
threads: 1
validate_before: true
init: runs/faust_r_points_dec/last.ckpt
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
  teacher: faust_r                      # the Laplacian-only WKS mesh model (faust_r_wks.yaml)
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
  max_steps: 2000
  gradient_clip_val: 1.0e+4
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 50
