"""Shared fixtures of the test suite (keep small; add what several test files need)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def rng():
    """A fresh, seeded random generator (tests stay reproducible)."""
    return np.random.default_rng(20240611)


def pose_looking_at(cu_um: float, cv_um: float, theta_rad: float) -> tuple[float, float, float]:
    """The pose that puts pattern point ``(cu, cv)`` (um) at the image centre (conventions.md:
    ``c = -R^T t``, so ``t = -R c``)."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return (float(-(c * cu_um - s * cv_um)), float(-(s * cu_um + c * cv_um)), float(theta_rad))


@pytest.fixture
def pose_at():
    """:func:`pose_looking_at` as a fixture."""
    return pose_looking_at
