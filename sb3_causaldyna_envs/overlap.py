"""Fractional success as both envs measure it: the overlap of two axis-aligned boxes over the goal box's volume."""

from __future__ import annotations

import numpy as np


def box_overlap_fraction(
    center_a: np.ndarray, half_a: np.ndarray | float, center_b: np.ndarray, half_b: np.ndarray | float
) -> np.ndarray:
    """Volume of the overlap of two axis-aligned boxes over the volume of box ``b`` (the goal).

    :param center_a: ``[..., dims]`` centres of box ``a``.
    :param half_a: its half-widths: ``[..., dims]``, or one number for a cube.
    :param center_b: ``[..., dims]`` centres of box ``b``.
    :param half_b: its half-widths: ``[..., dims]``, or one number for a cube.
    :return: ``[...]`` fractions in [0, 1] (0 for a box ``b`` of no volume), in the centres' dtype when
        the half-widths are numbers.
    """
    lo = np.maximum(center_a - half_a, center_b - half_b)
    hi = np.minimum(center_a + half_a, center_b + half_b)
    overlap = np.prod(np.maximum(hi - lo, 0.0), axis=-1)
    if np.ndim(half_b) == 0:
        # a Python number, so that float32 centres give a float32 fraction
        volume = max((2.0 * float(half_b)) ** np.shape(center_b)[-1], 1e-18)
    else:
        volume = np.maximum(np.prod(2 * np.asarray(half_b), axis=-1), 1e-18)
    return overlap / volume


__all__ = ["box_overlap_fraction"]
