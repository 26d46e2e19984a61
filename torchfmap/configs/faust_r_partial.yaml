# Learned partial matching on FAUST_r (the shipped `pretrained_partial`): the shipped WKS model
# (configs/faust_r_wks.yaml) fine-tuned on parts. Every training shape 000-079 also gives three
# plane cuts (25-40 % of the area removed) and three holed copies (3-6 holes, 10-25 %), each
# prepared at its full shape's scale and paired with the other full training shapes, trained with
# the partial loss (slanted orthogonality C C^T = diag(1_r, 0), r from the area ratio, and the
# part -> full soft-map coupling), mixed with the full-to-full pairs of the original loss.
# Unsupervised: ground truth is never used. Validation: parts of 080-099 onto other full shapes of
# 080-099 (network alone). 37 min on the 2-core CPU.
name: faust_r_partial
seed: 0
out: runs/faust_r_partial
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
  partial: [cut, holes, cut, holes, cut, holes]
  full_pairs: true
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
  w_partial_orth: 1.0
  tau: 0.07
  n_soft: 500
  lr: 3.0e-4
  scheduler: cosine
  lr_min_factor: 0.05
trainer:
  max_steps: 3000
  gradient_clip_val: 1.0e+4
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 50
