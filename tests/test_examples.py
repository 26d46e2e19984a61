"""The examples run as users run them, and their training lowers the held-out error."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", ["pointnet_fmap", "fmap_loss_head"])
def test_example_training_lowers_the_error(name):
    # 100 steps: measured 4.23 -> 3.30 (pointnet_fmap) and 3.78 -> 2.75 (fmap_loss_head).
    before, after = _load(name).main(100)
    assert 0 < after < 0.9 * before, (before, after)


def test_example_runs_from_the_command_line():
    out = subprocess.run([sys.executable, str(EXAMPLES / "pointnet_fmap.py"), "3"], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert "held-out bodies, mean geodesic error" in out.stdout
