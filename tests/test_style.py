"""The code is as ``ruff`` lints and formats it (``[tool.ruff]`` in pyproject.toml), so
the style the project follows is checked, not only asked for."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CODE = ("nmp_jax", "tests", "benchmarks")


@pytest.mark.parametrize(
    "args",
    [("check", *CODE, "notebooks"), ("format", "--check", *CODE)],
    ids=["lint", "format"],
)
def test_ruff(args):
    r = subprocess.run(
        [sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout + r.stderr
