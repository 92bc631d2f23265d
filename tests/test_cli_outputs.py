"""Output files of identify / rollout / simulate: never replaced without --overwrite, never claimed by two
commands at once, written atomically."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from phs_torch.cli.outputs import claimed_outputs, lock_path, write_atomically
from phs_torch.errors import ConfigError

from cli_helpers import run_cli



def test_an_existing_output_is_refused_naming_the_option(tmp_path):
    out = tmp_path / "r.npz"
    out.write_bytes(b"keep me")
    with pytest.raises(ConfigError, match=r"out: .*r\.npz exists; pass --overwrite"):
        with claimed_outputs({"out": out}, overwrite=False):
            pass
    assert out.read_bytes() == b"keep me" and not lock_path(out).exists()
    with claimed_outputs({"out": out}, overwrite=True):
        assert lock_path(out).exists()
    assert not lock_path(out).exists()


def test_a_second_claim_of_the_same_path_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "same.pt"
    with claimed_outputs({"out": out}, overwrite=False):
        with pytest.raises(ConfigError, match=r"out: .*same\.pt is being written by process \d+ .*lock file"):
            with claimed_outputs({"out": out}, overwrite=True):
                pass
        assert lock_path(out).exists()  # the refused claim leaves the holder's lock alone
    assert not lock_path(out).exists()


def test_a_killed_commands_lock_is_taken_over(tmp_path):
    out = tmp_path / "r.npz"
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    lock_path(out).write_text(f"{socket.gethostname()} {int(done.stdout)}\n")  # that process has exited
    with claimed_outputs({"out": out}, overwrite=False):
        assert lock_path(out).read_text().split()[1] != done.stdout.strip()


def test_a_failed_write_keeps_the_previous_file(tmp_path):
    out = tmp_path / "r.npz"
    np.savez(out, a=np.ones(2))

    def broken(tmp: Path) -> None:
        np.savez(tmp, a=np.zeros(2))
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomically(out, broken)
    assert np.load(out)["a"].tolist() == [1.0, 1.0]
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]  # no temporary left


@pytest.mark.parametrize("command", ["rollout", "simulate"])
def test_rollout_and_simulate_refuse_an_existing_output(tmp_path, capsys, command):
    out = tmp_path / "o.npz"
    out.write_bytes(b"previous")
    args = [command, "--ckpt_path", str(tmp_path / "missing.ckpt"), "--out", str(out), "--plot", "false"]
    args += ["--x0", "[1, 0]"] if command == "rollout" else ["--input", str(tmp_path / "in.npz")]
    with pytest.raises(SystemExit) as exit_info:
        run_cli(args)
    assert exit_info.value.code == 2
    assert f"out: {out} exists; pass --overwrite" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # with --overwrite it gets as far as the (missing) checkpoint
        run_cli([*args, "--overwrite", "true"])
    err = capsys.readouterr().err
    assert "missing.ckpt" in err and "exists" not in err and out.read_bytes() == b"previous"


def test_a_command_refuses_an_output_another_process_is_writing(tmp_path, capsys):
    out = tmp_path / "same.npz"
    args = ["rollout", "--ckpt_path", str(tmp_path / "missing.ckpt"), "--x0", "[1, 0]", "--out", str(out),
            "--plot", "false", "--overwrite", "true"]
    with claimed_outputs({"out": out}, overwrite=False):  # another rollout writing the same file
        with pytest.raises(SystemExit):
            run_cli(args)
    assert "out: " + str(out) + " is being written by process" in capsys.readouterr().err