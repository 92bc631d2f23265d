# The Silverbox benchmark (Wigren & Schoukens, ECC 2013) from its measured output and input alone.
#
#   phs-torch fit --config configs/silverbox.yaml          (from the project root; python -m phs_torch fit ... too)
#   phs-torch fit --config configs/silverbox.yaml --data.first_points 600 --model.max_iter 20   (a quick check)
#
# Data: data/silverbox_multisine.npz (data/README.md), training split = realisations 1-9 and their gaps
# (78,023 samples; phs_torch.systems.silverbox). Only the position y is measured (order 2): the windowed
# time-GP (SE, hyperparameters on 4 segments of 800 samples, windows of 128 with overlap 64) gives
# x = (q, p) and (dq/dtau, dp/dtau) with their variances, in standardised units (q = (y - y0)/s,
# p = T y'/s, tau = t/T; the units are kept in the checkpoint's phs_torch payload).
# Model: J = [[0, 1], [-1, 0]], R = diag(0, d), G = (0, g)^T with d and g learned (started from the
# least-squares linear model), the prior mean of H the kinetic energy p^2/2, an SE-ARD GP on the rest
# with M = 64 k-means inducing values of H, noise = the time-GP variances + a learned variance per row
# + AR(2) equation error on the acceleration row. Training: L-BFGS on the whitened collapsed bound of all
# training rows (one epoch = one L-BFGS run). The same recipe as experiments/silverbox.py. The run
# goes to outputs/silverbox/version_<k>/ (a new version per run: no run overwrites another's checkpoint).
# Simulation-error refinement after the fit (off here; docs/silverbox.md measures what it does), stored in the
# checkpoint that phs-torch simulate reads:
#   --model.refine "{window_length: 64, windows_per_batch: 64, steps: 40, lr: 0.01}"
seed_everything: 0
trainer:
  precision: 64-true
  accelerator: cpu
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  num_sanity_val_steps: 0
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: outputs    # the run folder: outputs/silverbox/version_<k>/ (checkpoints/silverbox.ckpt, logs, summary)
      name: silverbox
model:
  class_path: phs_torch.lightning.VariationalPHSLightningModule
  init_args:
    recipe: paper          # positions only (order 2): the one recipe takes first-order data
    structure:
      n: 2
      J: [[0, 1], [-1, 0]]
      R: {diagonal: [0, 0.1], learnable: [false, true]}
      G: {matrix: [[0], [1]], learnable: [[false], [true]]}
    num_inducing: 64
    learn_inducing_locations: false
    fit_mode: collapsed
    max_iter: 200
    hamiltonian_mean: {type: kinetic, velocity: [1]}
    regression_noise: {ar_rows: [1], ar_order: 2}
    linear_start: true
data:
  path: null
  source: silverbox
  source_options: {split: train}
  order: 2
  standardize: true
  noise_scale: 1.0
  estimator: windowed
  estimator_options: {window: 128, overlap: 64, hyperparameter_points: 800, hyperparameter_segments: 4, min_noise: 1.0e-10}
  batch_size: null
