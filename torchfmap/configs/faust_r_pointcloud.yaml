# Point clouds on FAUST_r: the shipped WKS model (configs/faust_r_wks.yaml) fine-tuned with every
# training shape 000-079 also given as a face-less point cloud of its vertices (the robust
# point-cloud Laplacian of Sharp & Crane 2020), paired with the meshes and with each other, so that
# its features stop depending on the mesh Laplacian they were trained on. Unsupervised: ground truth
# is never used. Validation: meshes of 080-099 (network alone); point clouds are measured after,
# by benchmarks/adaptation.py --model runs/faust_r_pointcloud/last.ckpt --sets faust,pointcloud
# --steps 0. Measured (benchmarks/RESULTS.md): 1000 steps (12 min) leave both where the shipped
# model is (point clouds 5.61 against 5.60, meshes 1.85 against 1.86), so it is not shipped.
name: faust_r_pointcloud
seed: 0
out: runs/faust_r_pointcloud
threads: 1
validate_before: true
init: faust_r                         # the Laplacian-only WKS model (faust_r_wks.yaml)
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
  discretizations: [pointcloud]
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
  max_steps: 1000
  gradient_clip_val: 1.0e+4
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 50
