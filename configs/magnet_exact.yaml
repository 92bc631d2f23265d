# The GP-PHS paper's magnet oscillator (Beckers et al., 2022) with the exact model.
#
#   phs-torch fit --config magnet_exact                          # simulated data (seed 0)
#   phs-torch fit --config magnet_exact --data.path my_data.npz  # the same model on your trajectories
#   phs-torch rollout --ckpt_path lightning_logs/magnet_exact/version_0/checkpoints/magnet_exact.ckpt \
#       --x0 "[-3, 0]" --t_end 100 --dt 0.01 --num_samples 0 --out magnet_rollout.npz
#
# Data: with no data.path, data.source simulates the paper's training set (x0 = [5, 0], u = 0.1 sin t,
# 0..50 s every 0.1 s, noise N(0, 0.15^2), seed 0). Known J and G; the damping r in R = diag(0, r) is
# learned with the GP hyperparameters by the exact marginal likelihood, by the one recipe (model.recipe:
# robust): Matern-5/2 time-GP derivatives with their joint error model (data.time_kernel), standardised units
# kept on the model, the polynomial-H pre-fit start, the errors-in-variables noise with a first fit on a
# thinned subset, then one L-BFGS step (one epoch) on all points. --model.init_args.recipe paper runs the GP-PHS
# paper's recipe instead (SE time-GP derivatives, their variances as a fixed heteroscedastic noise).
# At the end the fit summary (learned r with its standard error, kernel scalars, noise) is printed and,
# for the simulated data, the known-system metrics (learned r vs 0.1, H RMSE on [-4, 4]^2, trajectory
# MSE from [-3, 0], u = 0, 0..100 s); both are written to lightning_logs/magnet_exact/version_<k>/
# (a run with --data.path goes to lightning_logs/magnet_exact-<file stem>/version_<k>/).
seed_everything: 0
trainer:
  precision: 64-true
  accelerator: auto
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  num_sanity_val_steps: 0
model:
  class_path: phs_torch.lightning.ExactPHSLightningModule
  init_args:
    structure:
      n: 2
      J: [[0, 1], [-1, 0]]
      R: {diagonal: [0, 1.0], learnable: [false, true]}
      G: [[0], [1]]
    recipe: robust
    max_iter: 200
data:
  path: null
  source: magnet
  source_options: {num_points: 501, noise_std: 0.15, seed: 0}
  states: smoothed
  batch_size: null
