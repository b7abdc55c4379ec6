"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"
PLANAR = ROOT / "scenarios" / "planar-quads.toml"


@pytest.fixture
def paper_path() -> Path:
    return PAPER
