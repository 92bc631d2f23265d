# The GP-PHS paper's magnet oscillator (Beckers et al., 2022) by the robust identification
# (phs_torch.training.identify: Matern-5/2 time-GP derivatives with their joint error model, states, time and
# energy standardised, polynomial-H pre-fit start, the exact marginal likelihood by L-BFGS).
#
#   phs-torch identify --config magnet_identify                          # simulated data (seed 0)
#   phs-torch identify --config magnet_identify --data.path my_data.npz  # the same structure on your trajectories
#   phs-torch rollout --ckpt_path magnet_identify.ckpt --x0 "[-3, 0]" --t_end 20 --dt 0.05 --num_samples 64 \
#       --out magnet_identify_rollout.npz
#
# Data: with no data.path, data.source simulates the paper's training set (x0 = [5, 0], u = 0.1 sin t,
# 0..50 s every 0.1 s, noise N(0, 0.15^2)). Known J and G; the damping r in R = diag(0, r) is learned
# (its start value does not matter: the pre-fit sets it). Writes magnet_identify.ckpt (a checkpoint in the format
# of phs-torch fit; phs_torch.load_identification reads the identification back exactly) and magnet_identify.json
# (r with its standard error, warnings).
structure:
  n: 2
  J: [[0, 1], [-1, 0]]
  R: {diagonal: [0, 1.0], learnable: [false, true]}
  G: [[0], [1]]
data:
  path: null
  source: magnet
  source_options: {num_points: 501, noise_std: 0.15, seed: 0}
options: {}
out: magnet_identify.ckpt
