"""Shared fixtures; the meshes themselves are in _meshes.py."""

from __future__ import annotations

import numpy as np
import pytest

from _meshes import icosphere


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def sphere():
    return icosphere(2)
