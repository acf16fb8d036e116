"""The paper's disturbance model (section IV-B).

A value whose discretisation interval has width w is disturbed as
``x' = x + mu * w/2 + eps``, ``eps ~ N(0, v * (w/2)^2)``: the mean factor ``mu``
moves it by up to half an interval and the variance factor ``v`` spreads it,
both relative to the interval so one grid serves every observation, whatever
its unit. An unbounded outer interval takes the width of its inner
neighbour (``CompiledObservation.bin_width``). Missing values stay missing.
"""

from __future__ import annotations

import numpy as np

from qbfd.common.compiled import CompiledModel

#: The paper's grid: mean factor -1, -0.875, ..., 1 and variance factor 0, 0.125, ..., 2.
MEAN_FACTORS = tuple(round(-1 + 0.125 * i, 3) for i in range(17))
VARIANCE_FACTORS = tuple(round(0.125 * i, 3) for i in range(17))


def bin_widths(model: CompiledModel, names: tuple[str, ...]) -> list[np.ndarray]:
    """Per observation column, the width of each of its bins."""
    out = []
    for name in names:
        obs = model.observation(name)
        out.append(np.array([obs.bin_width(k) for k in range(obs.n_bins)]))
    return out


def disturb(
    values: np.ndarray,
    model: CompiledModel,
    names: tuple[str, ...],
    mean_factor: float,
    variance_factor: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Disturbed copy of ``values`` (shape (n, O), NaN for missing), columns named ``names``."""
    out = values.copy()
    widths = bin_widths(model, names)
    noise = rng.standard_normal(values.shape)
    for j, name in enumerate(names):
        col = values[:, j]
        present = ~np.isnan(col)
        obs = model.observation(name)
        half = widths[j][obs.bins(col[present])] / 2.0
        out[present, j] = col[present] + mean_factor * half + np.sqrt(variance_factor) * half * noise[present, j]
    return out
