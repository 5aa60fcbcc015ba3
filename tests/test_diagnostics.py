"""The pilot's diagnostics (``benchmarks/block_trajectories.py``): tilt and quaternion sign flips."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def trajectories():
    spec = importlib.util.spec_from_file_location("block_trajectories", ROOT / "benchmarks" / "block_trajectories.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def about(axis: str, deg: float) -> np.ndarray:
    """The ``(x, y, z, w)`` quaternion of a rotation by ``deg`` about ``axis``."""
    half = np.radians(deg) / 2
    q = np.zeros(4)
    q["xyz".index(axis)] = np.sin(half)
    q[3] = np.cos(half)
    return q


def test_tilt_is_the_angle_of_the_blocks_z_axis_from_vertical(trajectories):
    q = np.stack([about("z", 0), about("z", 170), about("x", 90), about("y", 30), -about("x", 90)])
    np.testing.assert_allclose(trajectories.tilt_deg(q), [0, 0, 90, 30, 90], atol=1e-6)


def test_sign_flips_count_jumps_to_minus_q_not_fast_rotations(trajectories):
    q = about("x", 40)
    path = np.stack([q, q, -q, -q, q, about("z", 120), about("z", 0)])
    # q -> -q twice; 40 deg about x -> 120 deg about z and 120 -> 0 deg are large real rotations, not flips
    assert trajectories.sign_flips(path) == 2
    assert trajectories.sign_flips(np.stack([about("z", d) for d in range(0, 180, 10)])) == 0
