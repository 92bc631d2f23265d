"""The fit summary: standard errors of the learned entries against an independent computation (the
finite-difference Hessian of the marginal likelihood in the entries themselves), learnable G, the
variational model without standard errors, warnings, and the text/JSON files."""

from __future__ import annotations

import json
import warnings

import lightning.pytorch as pl
import pytest
import torch

from phs_torch import fit_exact
from phs_torch.lightning import (
    ExactPHSLightningModule,
    FitSummaryWriter,
    PHSDataModule,
    VariationalPHSLightningModule,
    fit_summary,
    learned_entries,
)
from phs_torch.training import exact_mll_loss

torch.set_num_threads(1)

SPEC = {"n": 2, "J": [[0, 1], [-1, 0]], "R": {"diagonal": [0, 1.0], "learnable": [False, True]},
        "G": {"matrix": [[0], [0.5]], "learnable": [[False], [True]]}}
SOURCE = {"num_points": 251}  # 25 s of the paper's data: enough to identify r and the input gain


def _fit(module, tmp_path, **data):
    dm = PHSDataModule(source="magnet", source_options=SOURCE, **data)
    summary = FitSummaryWriter()
    trainer = pl.Trainer(precision="64-true", accelerator="cpu", devices=1, max_epochs=1, logger=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         enable_checkpointing=False, default_root_dir=str(tmp_path), callbacks=[summary])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(module, datamodule=dm)
    return summary, dm


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    module = ExactPHSLightningModule(SPEC)
    summary, dm = _fit(module, tmp_path_factory.mktemp("summary"))
    return module, summary, dm


def _set(structure, r: float, g: float) -> None:
    structure.R.entries.learned = r
    structure.G.entries.learned = g


def test_standard_errors_equal_the_inverse_hessian_in_the_entries(fitted):
    module, summary, _ = fitted
    model = module.model
    entries, _, _ = learned_entries(model)
    assert [e.name for e in entries] == ["R[2,2]", "G[2,1]"]
    r, g = (e.value for e in entries)
    fitted_state = {k: v.clone() for k, v in model.state_dict().items()}  # restored exactly below (a float round trip is not)
    assert 0.05 < r < 0.2 and 0.5 < g < 2.5  # the magnet: r = 0.1, G[2,1] = 1 (a weak input: g is loosely determined)
    # independent: central differences of the total negative log marginal likelihood in (r, g)
    def nll(dr: float, dg: float) -> float:
        _set(model.data_structure, r + dr, g + dg)
        with torch.no_grad():
            return float(exact_mll_loss(model.train())) * model.train_targets.numel()

    h = (1e-4 * r, 1e-4 * g)
    H = torch.zeros(2, 2, dtype=torch.float64)
    for i in range(2):
        for j in range(2):
            e_i = [0.0, 0.0]
            e_j = [0.0, 0.0]
            e_i[i], e_j[j] = h[i], h[j]
            H[i, j] = (nll(e_i[0] + e_j[0], e_i[1] + e_j[1]) - nll(e_i[0] - e_j[0], e_i[1] - e_j[1])
                       - nll(-e_i[0] + e_j[0], -e_i[1] + e_j[1]) + nll(-e_i[0] - e_j[0], -e_i[1] - e_j[1])) / (4 * h[i] * h[j])
    model.load_state_dict(fitted_state)
    model.eval()
    expected = torch.linalg.inv(H).diagonal().sqrt()
    for entry, se in zip(entries, expected.tolist()):
        assert entry.std_error == pytest.approx(se, rel=2e-3), entry.name
    # the summary the callback printed holds the same numbers
    assert [e.std_error for e in summary.summary.entries] == [e.std_error for e in entries]


def test_summary_files_and_contents(fitted, tmp_path, capsys):
    module, summary, dm = fitted
    result = summary.summary
    assert result.model == "ExactPHSLightningModule" and result.points == 251 and (result.n, result.m) == (2, 1)
    assert result.fit["evaluations"] == module.evaluations and result.fit["loss"] == module.final_loss
    # the one recipe's step-5 checks run before the summary is written: it holds their warnings (here the input gain,
    # whose pre-fit on these 25 s is 5x the GP fit's) and no others
    assert result.fit["converged"] is True and result.warnings == module.fit_warnings
    assert len(result.warnings) == 1 and "G[2,1]: the GP fit" in result.warnings[0]
    text_path, json_path = result.write(tmp_path)
    data = json.loads(json_path.read_text())
    assert [e["name"] for e in data["entries"]] == ["R[2,2]", "G[2,1]"] and data["fit"]["optimizer"] == "L-BFGS"
    text = text_path.read_text()
    for e in result.entries:
        lo, hi = e.value - 1.959963984540054 * e.std_error, e.value + 1.959963984540054 * e.std_error
        assert f"[{lo:.4g}, {hi:.4g}]" in text
    assert fit_summary(module, dm).entries == result.entries  # recomputing gives the same


def test_budget_warning_and_variational_without_standard_errors(tmp_path):
    module = ExactPHSLightningModule(SPEC, max_iter=3)
    summary, _ = _fit(module, tmp_path)
    assert summary.summary.fit["converged"] is False
    assert any("stopped at its iteration/evaluation budget" in w for w in summary.summary.warnings)
    sparse = VariationalPHSLightningModule(SPEC, recipe="paper", num_inducing=10, warm_start_points=60)
    summary, _ = _fit(sparse, tmp_path, batch_size=40)
    entries = summary.summary.entries
    assert [e.name for e in entries] == ["R[2,2]", "G[2,1]"] and all(e.std_error is None for e in entries)
    assert any("not available for this VariationalPHSModel" in n for n in summary.summary.notes)
    assert not any("budget" in w for w in summary.summary.warnings)  # no L-BFGS budget for minibatch epochs
    assert summary.summary.fit["epochs"] == 1 and summary.summary.fit["loss"] is not None


def test_an_entry_at_its_bound_is_reported():
    """R[1,1] learned on the magnet, whose first state has no damping: the likelihood drives it to 0."""
    spec = {**SPEC, "R": {"diagonal": [0.5, 1.0], "learnable": [True, True]}, "G": [[0], [1]]}
    dm = PHSDataModule(source="magnet", source_options=SOURCE)
    dm.setup()
    module = ExactPHSLightningModule(spec, recipe="paper", max_iter=300).attach(dm.train_data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_exact(module.model, max_iter=300)
    entries, warnings_, _ = learned_entries(module.model)
    first = entries[0]
    assert first.name == "R[1,1]" and first.at_bound and first.value < 1e-6
    assert first.std_error is None and entries[1].std_error > 0  # no Gaussian approximation on the boundary
    assert any("R[1,1]" in w and "is at its lower bound 0" in w for w in warnings_)
