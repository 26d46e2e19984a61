# The hybrid model (Bastian et al. 2024): the shipped WKS model (faust_r_wks.yaml) fine-tuned with a
# second functional map of the same features in each shape's elastic basis (the normal parts of a thin
# shell's softest vibration modes, torchfmap.bases.elastic_basis), trained by the same loss; its point
# map reads both maps. FAUST_r's split: train 000-079, validate on ordered pairs of 080-099.
# Sized for <= 2 h on the 2-core development CPU: ~15 min of precomputation (100 shapes, k_eig 128,
# 2 processes; much less when the bases are cached), then 0.7-1.3 s per step with one thread
# (depending on the machine's load): the shipped model's 4000 steps took 71 min.
name: faust_r_hybrid
seed: 0
out: runs/faust_r_hybrid
init: faust_r                         # the Laplacian-only WKS model (faust_r_wks.yaml)
threads: 1
validate_before: true
data:
  dataset: ../shared/data/FAUST_r       # relative to the working directory (the repository root)
  train: {start: 0, stop: 80, format: "tr_reg_{:03d}"}
  val: {start: 80, stop: 100, format: "tr_reg_{:03d}"}
  n_val_pairs: 20
  val_points: 1000                      # evenly spaced ground-truth rows of the 5000 (speed)
  k_eig: 128
  input: wks                            # intrinsic: invariant to rotations of the input
  n_wks: 128
  augment: {rotation: up, up_axis: y, scale: 0.1}
  k_elastic: 32                         # elastic functions per shape (model.k_elastic follows)
  num_workers: 2
model:
  network: diffusionnet
  width: 128
  n_blocks: 4
  out_channels: 256
  dropout: false
  k: 128                                # = k_eig: at step 1000, 1.74 against 2.49 with k = 50
  lam: 1.0e-3
  mask: resolvent
  w_bij: 1.0
  w_orth: 1.0
  w_lap: 0.0
  w_couple: 1.0
  w_refine: 0.0                         # C pulled to its features' refinement: 1.64 vs 1.59 (fine-tuning)
  tau: 0.07
  n_soft: 500                           # vertices per shape for the soft coupling term (1500: slower; 3.61 vs 3.10 at step 500)
  w_elastic: 1.0                        # the elastic map's loss against the Laplacian map's
  lr: 3.0e-4
  scheduler: cosine
  lr_min_factor: 0.05
trainer:
  max_steps: 1500
  gradient_clip_val: 1.0e+4             # gradient norm; typical norms are 3e3-7e3: only spikes are clipped
  val_check_interval: 250
  log_every_n_steps: 10
  accelerator: cpu
  devices: 1
  strategy: auto                        # e.g. ddp with devices: 2, or {name: ddp, process_group_backend: gloo}
  num_nodes: 1
  deterministic: true
  progress_bar_refresh: 50
