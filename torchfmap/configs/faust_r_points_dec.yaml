# The shipped point-cloud model (faust_r_points_n10.yaml) fine-tuned for 750 steps on the training
# shapes as uniform point clouds and, beside each, its decimated mesh's vertices as a point cloud
# (denser where the surface curves, as scanners' clouds are): on such clouds of the training shapes
# the 10-neighbour model's error rose from 2.9 to 15 (benchmarks/RESULTS.md). Run the chain up to
# faust_r_points_n10.yaml first; its last checkpoint is this run's start. Unsupervised.
name: faust_r_points_dec
seed: 0
out: runs/faust_r_points_dec
threads: 1
validate_before: true
init: runs/faust_r_points_n10/last.ckpt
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
