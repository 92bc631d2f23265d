"""Every ```python block of the README and of the pages in docs/ runs as written, in a fresh directory: a block
runs on its own, unless its first line says ``# continues ...``; then it runs after (in the namespace of) the last
block of the same file that runs on its own."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.M | re.S)


BLOCKS = python_blocks(README)


def run_blocks(blocks: list[str], name: str) -> list[dict]:
    """Run ``blocks`` in order; returns the namespace of every block that runs on its own."""
    torch.manual_seed(0)
    namespace: dict = {}
    spaces = []
    for i, block in enumerate(blocks):
        if not block.startswith("# continues"):
            namespace = {"__name__": f"{name}_block_{i}"}
            spaces.append(namespace)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                exec(compile(block, f"{name} python block {i + 1}", "exec"), namespace)
            except Exception as err:  # noqa: BLE001 - say which block failed
                pytest.fail(f"{name} python block {i + 1} failed: {type(err).__name__}: {err}\n{block}")
    return spaces


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 4
    assert not BLOCKS[0].startswith("# continues")
    for page in DOCS:
        blocks = python_blocks(page)
        assert not blocks or not blocks[0].startswith("# continues"), page.name


def test_the_readme_links_every_docs_page():
    text = README.read_text()
    index = (ROOT / "docs" / "README.md").read_text()
    for page in DOCS:
        if page.name != "README.md":
            assert f"docs/{page.name}" in text, page.name
            assert f"({page.name})" in index, page.name


def test_every_python_block_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = run_blocks(BLOCKS, "README.md")[0]
    # the quickstart's numbers are what its comments say
    r = float(first["structure"].dissipation()[1, 1].detach())
    assert abs(r - 0.1) < 0.02 and first["traj"].shape == (2001, 1, 2)
    assert first["model"].data_structure is first["structure"]
    assert first["bands"].trajectories.shape == (2001, 64, 1, 2)


@pytest.mark.parametrize("page", [p for p in DOCS if python_blocks(p)], ids=lambda p: p.name)
def test_every_python_block_of_the_docs_runs_as_written(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_blocks(python_blocks(page), f"docs/{page.name}")
