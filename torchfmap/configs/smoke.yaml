# A handful of steps on tiny synthetic shapes (730 vertices): for tests.
name: smoke
seed: 0
threads: 1
data:
  dataset: synthetic
  synthetic: {n_shapes: 6, seed: 1, resolution: 1, remesh: true}
  train: {start: 0, stop: 4}
  val: {start: 4, stop: 6}
  n_val_pairs: 2
  val_points: 200
  k_eig: 24
  input: xyz
  augment: {rotation: none, scale: 0.0}
  num_workers: 0
  progress: false
model:
  network: diffusionnet
  width: 16
  n_blocks: 2
  out_channels: 32
  k: 12
  lam: 1.0e-3
  w_bij: 1.0
  w_orth: 1.0
  w_couple: 1.0
  tau: 0.07
  n_soft: 300
  lr: 2.0e-3
  scheduler: none
trainer:
  max_steps: 20
  val_check_interval: 10
  log_every_n_steps: 1
  accelerator: cpu
  devices: 1
  strategy: auto
  deterministic: true
  progress_bar_refresh: 0
  enable_model_summary: false
