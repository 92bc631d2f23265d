# The magnet oscillator with the sparse variational model (minibatch ELBO).
#
#   phs-torch fit --config magnet_variational
#   phs-torch fit --config magnet_variational --config trainer/ddp_cpu   # 2 CPU processes
#
# Same data as configs/magnet_exact.yaml (the paper's 501 points, seed 0). M = 64 inducing values of H.
# The model starts from the collapsed-bound optimum (L-BFGS, warm_start_points: all 501 here; take a
# random subset for large data), then natural-gradient steps on q(v) plus Adam on the hyperparameters,
# J/R entries and inducing points refine on minibatches of 128 points (small steps: from the warm start
# larger Adam steps random-walk away from the optimum). Results: README, "The magnet oscillator".
# data.batch_size is per process: with DDP on D devices one optimizer step sees D * batch_size points.
# The shuffled order of every epoch is fixed by data.shuffle_seed and the epoch (a resumed run repeats it).
seed_everything: 0
trainer:
  precision: 64-true
  accelerator: auto
  devices: 1
  max_epochs: 200
  log_every_n_steps: 1
  num_sanity_val_steps: 0
model:
  class_path: phs_torch.lightning.VariationalPHSLightningModule
  init_args:
    recipe: paper          # the minibatch ELBO (data-parallel with trainer/ddp_*); the one recipe's sparse model: magnet_sparse
    structure:
      n: 2
      J: [[0, 1], [-1, 0]]
      R: {diagonal: [0, 1.0], learnable: [false, true]}
      G: [[0], [1]]
    num_inducing: 64
    variational_distribution: natural
    lr: 0.003
    natural_lr: 0.05
    warm_start_points: 501
data:
  path: null
  source: magnet
  source_options: {num_points: 501, noise_std: 0.15, seed: 0}
  batch_size: 128
  shuffle: true
