# A model for point clouds: the WKS recipe of faust_r_wks.yaml trained from scratch with every
# shape, training (000-079) and validation (080-099), given as a face-less point cloud of its
# vertices, so that the network learns on the point-cloud Laplacian (Sharp & Crane 2020) it reads at
# test time instead of adapting mesh features to it. Unsupervised: ground truth is never used.
# Validation: the point clouds of 080-099, network alone (heat geodesics on the point clouds).
name: faust_r_points
seed: 0
out: runs/faust_r_points
threads: 1
validate_before: true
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
  tau: 0.07
  n_soft: 500
  lr: 1.0e-3
  scheduler: cosine
  lr_min_factor: 0.05
trainer:
  max_steps: 2500
  gradient_clip_val: 1.0e+4
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 50
