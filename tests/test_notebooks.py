"""The notebooks run top to bottom as stored (without outputs); a failing cell fails CI."""

import os
import re
import shutil
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_notebooks_exist():
    assert {p.name for p in NOTEBOOKS} >= {
        "ssa_vs_cbf.ipynb",
        "define_your_own_index.ipynb",
        "any_robot.ipynb",
        "looking_ahead.ipynb",
    }


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{path.name} has outputs"


@pytest.mark.skipif(shutil.which("cc") is None, reason="the notebooks compile filters")
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
@pytest.mark.slow
def test_notebook_runs(path, tmp_path, monkeypatch):
    root = str(Path(__file__).resolve().parents[1])  # the kernel imports examples/ from here
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    )
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    text = "\n".join(
        out.get("text", "") for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs
    )
    images = sum(
        "image/png" in out.get("data", {})
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.outputs
    )
    if path.stem == "ssa_vs_cbf":
        assert images == 6, f"2 control spaces and 4 episodes; drew {images}"
        assert "infeasible" in text and "paths split at step" in text
    elif path.stem == "any_robot":
        assert images == 3, f"the three closed loops; drew {images}"
        assert "RelativeDegreeError" in text and "proved" in text
        assert "smallest margin" in text and "headway barrier" in text
        assert "CBF claim on the safe set: proved" in text and "whole box: refuted" in text
        assert "each row alone: proved" in text and "together: refuted" in text
        assert "leader at 11 m/s or more: proved" in text
        assert "leader at 5 m/s: infeasible from t =" in text
        assert "leader at 12 m/s: never infeasible" in text
    elif path.stem == "looking_ahead":
        assert images == 2, f"one episode behind each filter; drew {images}"
        counts = {
            name: int(re.search(rf"^{name}: (\d+) of 30 episodes", text, re.M).group(1))
            for name in ("SSA", "predictive SSA")
        }
        assert counts["predictive SSA"] < counts["SSA"], counts  # the pocket is seen coming
        assert "2 steps before: SSA's answer, then braking: holds False" in text
    else:
        assert images == 1, f"the closed loop; drew {images}"
        assert "refuted" in text or "proved" in text
        assert "closest approach" in text
