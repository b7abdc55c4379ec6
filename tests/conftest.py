"""Shared fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# CI runs the same examples every time (a failure found elsewhere is then added as an
# explicit case); people running the tests locally get fresh examples.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"
PLANAR = ROOT / "scenarios" / "planar-quads.toml"


@pytest.fixture
def paper_path() -> Path:
    return PAPER
