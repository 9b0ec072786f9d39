"""1-D interpolation kernels shared by tile extraction and stitching: cardinal B-spline weights."""

from __future__ import annotations

from math import comb, factorial

import numpy as np

SPLINE_ORDERS = {"cubic": 3, "quintic": 5}


def bspline_weights(f: np.ndarray, order: int) -> list[tuple[int, np.ndarray]]:
    """[(d, w), ...]: weights w of the coefficients at floor(x) + d of the cardinal B-spline of odd
    ``order`` (3 or 5) at x = floor(x) + f, 0 <= f < 1; d runs over -(order - 1)/2 .. (order + 1)/2.

    Applied to the coefficients of ``scipy.ndimage.spline_filter1d`` (same order) they give the
    interpolating spline, as ``scipy.ndimage.map_coordinates`` does.
    """
    if order == 3:  # the cubic in closed form (the hot path of the reference sampling)
        return [(-1, (1 - f) ** 3 / 6), (0, (3 * f**3 - 6 * f**2 + 4) / 6),
                (1, (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6), (2, f**3 / 6)]
    if order != 5:
        raise ValueError(f"B-spline order must be 3 or 5; got {order}")
    out = []
    for d in range(-2, 4):  # beta_5(x) = sum_k (-1)^k C(6, k) (x + 3 - k)_+^5 / 5!
        w = np.zeros_like(f)
        for k in range(7):
            z = np.maximum(f - d + 3 - k, 0.0)
            z2 = z * z
            w += (-1) ** k * comb(6, k) * (z2 * z2 * z)
        out.append((d, w / factorial(5)))
    return out
