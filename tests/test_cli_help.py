"""What a new user reads: ``phs-torch --help`` lists every subcommand with a line each; ``fit --help`` is
short and every option it names exists; ``--help full`` is Lightning's; ``rollout``/``simulate``
explain every option in plain text; the structure example of the help builds."""

from __future__ import annotations

import re

import pytest
import yaml

from phs_torch.cli.help import COMMANDS, STRUCTURE_SPEC
from phs_torch.cli.rollout import _OWN as ROLLOUT_OWN
from phs_torch.cli.simulate import _OWN as SIMULATE_OWN
from phs_torch.cli.options import SHARED_OPTIONS
from phs_torch.structure import build_structure
from cli_helpers import run_cli


def _help(args, capsys) -> str:
    try:
        run_cli(args)
    except SystemExit as exit_:
        assert exit_.code in (0, None)
    return capsys.readouterr().out


def test_main_help_lists_every_subcommand(capsys):
    text = _help(["--help"], capsys)
    assert _help([], capsys) == text
    for name in ("fit", "validate", "test", "predict", "rollout", "simulate", "compose"):
        assert re.search(rf"^  {name} +\S", text, re.M), name
    assert list(COMMANDS) == ["fit", "validate", "test", "predict", "rollout", "simulate", "compose"]


def test_every_option_of_identify_is_an_option_of_fit():
    """One path: each keyword of the Python identify() is an option of phs-torch fit (a hyperparameter of the one
    recipe's modules or of the data module, under its own name or the one below), or a function only Python passes."""
    import inspect

    from phs_torch.lightning import ExactPHSLightningModule, PHSDataModule, VariationalPHSLightningModule
    from phs_torch.training import identify

    renamed = {"noise_scale": "error_model_scale", "model": "class_path", "dx": "derivatives", "dx_var": "derivatives"}
    python_only = {"hamiltonian_mean", "progress"}  # a torch function of the states; a callback
    options = {**{f"model.{k}": k for cls in (ExactPHSLightningModule, VariationalPHSLightningModule)
                  for k in inspect.signature(cls).parameters}, "model.class_path": "class_path",
               **{f"data.{k}": k for k in inspect.signature(PHSDataModule).parameters}}
    names = set(options.values())
    keywords = [p.name for p in inspect.signature(identify).parameters.values() if p.kind is p.KEYWORD_ONLY]
    assert len(keywords) > 20
    for name in keywords:
        assert name in python_only or renamed.get(name, name) in names, name


def test_fit_help_is_short_and_names_real_options(capsys):
    text = _help(["fit", "--help"], capsys)
    assert len(text.splitlines()) < 90
    assert "magnet_exact" in text and "--help full" in text and "structure:" in text
    full = _help(["fit", "--help", "full"], capsys)
    assert len(full.splitlines()) > 300 and "--trainer.max_epochs" in full and full.startswith("usage: phs-torch ")
    named = set(re.findall(r"(--[a-z_]+(?:\.[a-z_]+)+|--(?:ckpt_path|run_name|num_threads|seed_everything|config))", text))
    assert len(named) > 15
    for option in sorted(named):
        if option == "--model.class_path":
            assert "--model CONFIG | CLASS_PATH_OR_NAME" in full
        else:
            assert option in full or option.startswith("--model.init_args"), option
    model_help = _help(["fit", "--model.help", "phs_torch.lightning.ExactPHSLightningModule"], capsys)
    model_help += _help(["fit", "--model.help", "phs_torch.lightning.VariationalPHSLightningModule"], capsys)
    # (the model's help shows --model.X, the short form of --model.init_args.X)
    for option in sorted(o for o in named if o.startswith("--model.init_args.")):
        assert option.replace(".init_args", "") in model_help, option
    for short in re.findall(r"\.(max_iter|lr|tolerance|derivative_noise|learn_additional_noise|num_inducing|natural_lr|"
                            r"schedule|variational_distribution|warm_start_points)\b", text):
        assert f"--model.{short} " in model_help, short
    for command in ("validate", "test", "predict"):
        assert len(_help([command, "--help"], capsys).splitlines()) < 20


def test_structure_example_of_the_help_builds():
    example = yaml.safe_load(STRUCTURE_SPEC[STRUCTURE_SPEC.index("  structure:"):])["structure"]
    structure = build_structure(example)
    assert structure.n == 2 and structure.m == 1
    # the commented alternatives build too
    for line in STRUCTURE_SPEC.splitlines():
        match = re.match(r"\s+# ([JRG]): (.+?)\s+#", line)
        if match:
            build_structure({**example, match.group(1): yaml.safe_load(match.group(2))})


@pytest.mark.parametrize("command, own", [("rollout", ROLLOUT_OWN), ("simulate", SIMULATE_OWN)])
def test_rollout_and_simulate_explain_every_option(command, own, capsys):
    text = _help([command, "--help"], capsys)
    assert "``" not in text and ":math:" not in text and ":class:" not in text  # no reStructuredText
    for name, _, _, description in [*own, *SHARED_OPTIONS]:
        assert f"--{name}" in text, name
        assert description.split()[0] in text, name
        assert len(description) > 10
