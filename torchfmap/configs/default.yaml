# The embedded synthetic family of articulated bodies (generated from code, no data files):
# trains in a few minutes on a 2-core CPU and prints the final validation geodesic error.
name: default
seed: 0
out: runs/default
threads: 1                 # torch intra-op threads (1 is fastest on a shared 2-core machine)
validate_before: true      # report the untrained network's error too (step 0)
data:
  dataset: synthetic
  synthetic: {n_shapes: 20, seed: 0, resolution: 1, amount: 1.0, remesh: true}
  train: {start: 0, stop: 16}      # body_000 .. body_015
  val: {start: 16, stop: 20}       # body_016 .. body_019: all 12 ordered pairs
  n_val_pairs: 12
  val_points: null                 # all ground-truth rows
  k_eig: 64
  input: xyz
  augment: {rotation: up, up_axis: z, scale: 0.1}
  num_workers: 2                   # processes computing the operators
model:
  network: diffusionnet
  width: 64
  n_blocks: 4
  out_channels: 128
  dropout: false
  k: 30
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
  max_steps: 1500
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 20
