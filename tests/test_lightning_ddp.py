"""DDP: the variational model on 2 CPU processes (gloo) reaches the parameters of 1 process.

With one minibatch per process and epoch (batch_size N/2 on each of 2 ranks, no shuffling, N even),
DistributedSampler hands each rank half of the data and DDP averages the two per-output ELBO
gradients: that is the full-batch gradient, so both runs follow the same path up to rounding.
The DDP run is a ``python -m phs_torch fit`` subprocess (``strategy: ddp`` relaunches the command); the
one-process run is the same command in this process (one interpreter start fewer).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from cli_helpers import run_cli

ROOT = Path(__file__).resolve().parents[1]
N = 40
EPOCHS = 6


def _config(tmp: Path, name: str) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "magnet_variational.yaml").read_text())
    cfg["trainer"].update(
        callbacks=[{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                    "init_args": {"dirpath": str(tmp / name), "filename": "model", "enable_version_counter": False}}],
        logger=False, enable_progress_bar=False, enable_model_summary=False, max_epochs=EPOCHS,
    )
    # the config's warm start (every rank on the same subset), then larger steps, so that the
    # minibatch steps (what DDP distributes) move the model far from it
    cfg["model"]["init_args"].update(num_inducing=8, warm_start_points=20, lr=0.03, natural_lr=0.2)
    cfg["data"].update(source_options={"num_points": N, "t_end": 8.0}, shuffle=False)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _fit(tmp: Path, *args: str) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run([sys.executable, "-m", "phs_torch", "fit", *args, "--known_system.system", "none"], cwd=tmp, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(), reason="needs gloo")
def test_ddp_two_cpu_processes_match_one_process(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_cli(["fit", "--config", str(_config(tmp_path, "one")), "--data.batch_size", str(N), "--known_system.system", "none"])
    _fit(tmp_path, "--config", str(_config(tmp_path, "two")), "--config", str(ROOT / "configs" / "trainer" / "ddp_cpu.yaml"),
         "--data.batch_size", str(N // 2))
    one = torch.load(tmp_path / "one" / "model.ckpt", weights_only=True)
    two = torch.load(tmp_path / "two" / "model.ckpt", weights_only=True)
    assert one["global_step"] == two["global_step"] == EPOCHS * 2  # NGD + Adam steps, one batch per epoch
    for key, value in one["state_dict"].items():
        if value.is_floating_point() and value.numel() and "constraint" not in key:
            torch.testing.assert_close(two["state_dict"][key], value, rtol=1e-6, atol=1e-8, msg=key)
    r = float(torch.nn.functional.softplus(one["state_dict"]["model.covar_module.structure.R.entries.raw_learned"]))
    assert abs(r - 1.0) > 0.05  # trained away from its initial value 1
