# The magnet oscillator (Beckers et al., 2022) with the sparse variational GP-PHS, trained by the one recipe:
#
#   phs-torch fit --config magnet_sparse
#
# The one recipe (model.recipe: robust, as identify(..., model="variational") in Python): Matern-5/2 time-GP
# derivatives with their joint error model kept within a band of lags (time-GP windows of model.window points:
# linear in the number of samples), standardised units kept on the model as its transform, the polynomial-H
# pre-fit start, a first exact fit on a thinned subset whose vector field's Jacobian enters the banded
# errors-in-variables noise, then L-BFGS on the collapsed (Titsias) bound of all points with M = 64 k-means
# inducing values of H (one epoch = one L-BFGS run). The run goes to outputs/magnet_sparse/version_<k>/.
seed_everything: 0
trainer:
  precision: 64-true
  accelerator: auto
  devices: 1
  max_epochs: 1
  log_every_n_steps: 1
  num_sanity_val_steps: 0
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: outputs
      name: magnet_sparse
model:
  class_path: phs_torch.lightning.VariationalPHSLightningModule
  init_args:
    recipe: robust
    structure:
      n: 2
      J: [[0, 1], [-1, 0]]
      R: {diagonal: [0, 1.0], learnable: [false, true]}
      G: [[0], [1]]
    num_inducing: 64
    max_iter: 200
data:
  path: null
  source: magnet
  source_options: {num_points: 501, noise_std: 0.15, seed: 0}
  batch_size: null
