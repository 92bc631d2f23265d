"""The help texts of ``phs-torch``: the command list, and short helps of the LightningCLI subcommands.

Lightning's own help of ``fit`` lists every Trainer flag (hundreds of lines); the short help here
shows the options a GP-PHS user sets (data, model, structure, runs) and points to ``--help full`` for
the rest. Written out by hand because the model options live in two subclasses that jsonargparse shows
only one at a time; ``tests/test_cli_help.py`` checks that every option named here exists.
"""

from __future__ import annotations

from ..settings import NUM_THREADS_ENV

__all__ = ["COMMANDS", "STRUCTURE_SPEC", "lightning_help", "main_help"]

#: the subcommands of ``phs-torch`` with their one-line descriptions
COMMANDS: dict[str, str] = {
    "fit": "train a GP-PHS model from a YAML config; writes a checkpoint, logs and a fit summary",
    "validate": "derivative RMSE of a checkpoint on the config's validation trajectories",
    "test": "the same on the test split (the validation trajectories)",
    "predict": "posterior dx/dt and H (with variances) at the data's states -> predictions.npz",
    "rollout": "trajectories of a checkpoint from initial states (constant input), with bands -> .npz + .png",
    "simulate": "a checkpoint driven by a recorded input signal (t, u from an .npz), with bands -> .npz + .png",
    "compose": "a composite of learned and known PHS parts from a YAML config, driven, with bands -> .npz",
}

STRUCTURE_SPEC = """\
Structure spec (model.init_args.structure): the state dimension n and the matrices J (skew), R (PSD),
G (n x m); a plain matrix is fixed, a mapping makes entries learnable (learned with the GP by the
marginal likelihood; R's learned entries stay >= 0):

  structure:
    n: 2
    J: [[0, 1], [-1, 0]]                            # fixed (default: zeros)
    # J: {upper: [1.0], learnable: true}            #   learnable: the strict upper triangle, row-major
    # J: {matrix: [[0, 1], [-1, 0]], learnable: [true]}
    R: {diagonal: [0, 1.0], learnable: [false, true]}   # diag(0, r), r learned from 1.0
    # R: {factor: [[0.1, 0], [0, 0.1]]}             #   full R = L L^T, all learned (null: 0.1 I)
    # R: [[0, 0], [0, 0.1]]                         #   fixed
    G: [[0], [1]]                                   # fixed input matrix (m = 1; omit: no input)
    # G: {matrix: [[0], [1]], learnable: [[false], [true]]}   # an unknown input gain
"""

_RUN = f"""\
Runs and outputs:
  --trainer.max_epochs N     epochs (exact model: one L-BFGS step of up to max_iter iterations each)
  --ckpt_path PATH | last    resume from a checkpoint (last: this run's newest); checked before any data are read
  --run_name NAME            the run folder's name (default: the config's name + the data file's stem)
  --num_threads N            torch CPU threads (default: ${NUM_THREADS_ENV}, else 1 on machines with <= 2 cores)
  --known_system.system S    auto (default: metrics against the known system the data were simulated from,
                             none for your own files) | none | magnet | coupled_msd
  --trainer.enable_progress_bar false, --seed_everything N (default 0), --trainer.accelerator gpu
  Every run writes lightning_logs/<run>/version_<k>/ (k: the next free version, never another run's):
  metrics.csv, config.yaml, hparams.yaml, summary.txt + summary.json (learned entries with standard
  errors), checkpoints/<run>.ckpt; the command prints the paths.
"""

_FIT = f"""\
usage: phs-torch fit --config CONFIG [--data.path FILE] [options]
       phs-torch fit --help full      (every option, Trainer flags included)

Train a GP-PHS model (dx/dt = (J - R) grad H(x) + G u, GP prior on H) from a YAML config.

  phs-torch fit --config magnet_exact                          # the paper's magnet oscillator
  phs-torch fit --config magnet_exact --data.path my_data.npz  # the same model on your trajectories

Configs: a YAML file, or a config shipped with phs_torch by name: {{configs}}.
Several --config are merged in order (e.g. --config magnet_variational --config trainer/ddp_cpu).

Data (--data.*, phs_torch.lightning.PHSDataModule):
  --data.path FILE           .npz with t (N,), x (N, n), optional u (N, m), dx, dx_var, trajectory (N,) ids;
                             or .csv with columns t, x0.., u0.., dx0.., dx_var0.., trajectory
  --data.source NAME         a known system simulated when no path is given: magnet, coupled_msd
  --data.source_options MAP  e.g. "{{num_points: 201, noise_std: 0.1, seed: 1}}"; magnet: num_points alone
                             keeps the paper's step of 0.1 s (the first points), t_end spreads them over 0..t_end
  --data.states S            smoothed (time-GP posterior mean, default) | observed
  --data.val_fraction F      hold out this fraction of the trajectories for validation (val/derivative_rmse)
  --data.batch_size B        points per minibatch; null: one full batch (what the exact model needs)
  --data.first_points K      keep the first K samples of every trajectory

Model (--model.class_path, --model.init_args.*):
  --model.class_path C       phs_torch.lightning.ExactPHSLightningModule (exact GP, L-BFGS) or
                             phs_torch.lightning.VariationalPHSLightningModule (inducing points, minibatch ELBO)
  --model.init_args.structure SPEC   J, R, G (below); e.g. "{{n: 2, J: [[0, 1], [-1, 0]], G: [[0], [1]]}}"
  exact:        --model.init_args.max_iter N (L-BFGS iterations per epoch), .lr, .tolerance, .tolerance_nats,
                .derivative_noise true|false, .learn_additional_noise true|false
  variational:  --model.init_args.num_inducing M, .lr, .natural_lr, .schedule cosine|constant,
                .variational_distribution natural|cholesky, .warm_start_points K
  (phs-torch fit --model.help ExactPHSLightningModule: every option of a model class)

{_RUN}
{STRUCTURE_SPEC}"""

_EVALUATE = """\
usage: phs-torch {command} --config CONFIG --ckpt_path CKPT [--data.path FILE] [options]
       phs-torch {command} --help full      (every option, Trainer flags included)

{description}.

  --config CONFIG            the config of the training run (a file, or a shipped name: {configs})
  --ckpt_path CKPT           the checkpoint (its model hyperparameters replace the config's)
  --data.path FILE           the trajectories (default: the config's data)
  --num_threads N            torch CPU threads
  Outputs go to lightning_logs/<run>/version_<k>/ (a new version){extra}.
"""


def main_help(prog: str = "phs-torch") -> str:
    """``phs-torch --help``: the subcommands and where to read more."""
    width = max(len(name) for name in COMMANDS)
    lines = [
        f"usage: {prog} <command> [options]     ({prog} <command> --help for a command's options)",
        "",
        "Gaussian-process port-Hamiltonian systems (GP-PHS): learn dx/dt = (J - R) grad H(x) + G u from",
        "trajectories with a GP prior on H, and predict with calibrated uncertainty.",
        "",
        "commands:",
        *[f"  {name:<{width}}  {text}" for name, text in COMMANDS.items()],
        "",
        "examples:",
        f"  {prog} fit --config magnet_exact",
        f"  {prog} fit --config magnet_exact --data.path my_data.npz",
        f"  {prog} rollout --ckpt_path CKPT --x0 \"[-3, 0]\" --t_end 20 --num_samples 64 --out rollout.npz",
        f"  {prog} simulate --ckpt_path CKPT --input signal.npz --out response.npz",
        "",
        f"options: -h/--help, --version. CPU threads: --num_threads or ${NUM_THREADS_ENV}.",
    ]
    return "\n".join(lines) + "\n"


def lightning_help(command: str, configs: list[str]) -> str:
    """The short help of ``fit``, ``validate``, ``test`` or ``predict``."""
    names = ", ".join(configs) or "(none found)"
    if command == "fit":
        return _FIT.replace("{configs}", names)
    extra = ", predictions.npz" if command == "predict" else ", metrics.csv"
    return _EVALUATE.format(command=command, description=COMMANDS[command][0].upper() + COMMANDS[command][1:],
                            configs=names, extra=extra)
