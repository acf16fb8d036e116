"""QBFD with soft evidence: an improved variant, not in the paper.

The paper blames its drop under strong disturbance on the grounding of raw
values to discrete levels (section IV-C): a reading just across an edge is
taken as certain evidence for the wrong level. Here a reading is instead
weighed by how likely it is under each level, assuming the value of a level
is spread uniformly over its bin and measured with Gaussian noise::

    P(z | level k) = [Φ((b_k - z)/σ_k) - Φ((a_k - z)/σ_k)] / w_k,   σ_k = noise_scale · w_k / 2
    P(z | root cause s) = Σ_k cpt[s, k] · P(z | level k)

for bin k = [a_k, b_k) of width w_k (an unbounded outer bin has one edge and
the width of its inner neighbour, as in the disturbance model). Far inside a
bin this is the bin's own density, so on clean data the variant behaves like
the paper's filter; near an edge the evidence is shared between the two
levels instead of flipping. Every observation is non-negative, so the
lowest level (silence) spans [0, e_0) instead of borrowing its neighbour's
width, which blurred silence into "low". An observation of two levels (one
edge: a flag such as ``alive``, or a derived share or rate with a single
threshold) has no bin width to measure noise by, so its reading is taken
as its level, exactly as in the paper's filter. Filtering is otherwise the
exact DBN filter.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
from pydantic import Field

from qbfd.common.compiled import CompiledModel, CompiledObservation
from qbfd.diagnoser.dbn import IMPOSSIBLE_EVIDENCE
from qbfd.diagnoser.plugins.base import PluginEstimate, PluginSettings
from qbfd.diagnoser.plugins.qbfd import QbfdPlugin

_SQRT2 = math.sqrt(2.0)


class SoftQbfdSettings(PluginSettings):
    #: Measurement noise as a share of half a bin width (1.0: σ = w/2).
    noise_scale: float = Field(default=0.5, gt=0.0, le=10.0)


class _SoftObservation:
    """Precomputed bin bounds and noise of one observation."""

    def __init__(self, obs: CompiledObservation, noise_scale: float):
        self.hard = obs if obs.n_bins == 2 else None  # no width to spread a reading over
        k = obs.n_bins
        edges = obs.edges
        self.lower = np.concatenate([[-math.inf], edges])
        self.upper = np.concatenate([edges, [math.inf]])
        self.width = np.array([obs.bin_width(i) for i in range(k)])
        if edges[0] > 0:
            # every observation the agent sends or the diagnoser derives is a
            # count, a rate or a share: none is negative, so the lowest level
            # (silence) spans [0, e0), not a width borrowed from its neighbour
            self.width[0] = float(edges[0])
        self.sigma = noise_scale * self.width / 2.0
        self.cpt_t = obs.cpt.T.copy()  # (K, S)

    def likelihood(self, z: float) -> np.ndarray:
        """P(z | root cause) for every state, shape (S,)."""
        if self.hard is not None:
            return self.hard.likelihood(z)
        k = len(self.width)
        per_level = np.empty(k)
        for i in range(k):
            hi = 1.0 if self.upper[i] == math.inf else _phi((self.upper[i] - z) / self.sigma[i])
            lo = 0.0 if self.lower[i] == -math.inf else _phi((self.lower[i] - z) / self.sigma[i])
            per_level[i] = max(hi - lo, 0.0) / self.width[i]
        return per_level @ self.cpt_t


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / _SQRT2))


class SoftQbfdPlugin(QbfdPlugin):
    """QBFD with soft (likelihood) evidence instead of hard bins; see the module docstring."""

    name = "qbfd_soft"
    Settings = SoftQbfdSettings

    def __init__(self, model: CompiledModel, settings: Mapping[str, Any] | None = None):
        super().__init__(model, settings)
        self._obs = {o.name: _SoftObservation(o, self.settings.noise_scale) for o in model.observations}

    def step(self, evidence: Mapping[str, float] | None, dt: float) -> PluginEstimate:
        f = self.filter
        f.predict(self.slices(dt))
        if evidence:
            likelihood = np.ones(self.model.n_states)
            for name, value in evidence.items():
                soft = self._obs.get(name)
                if soft is not None and value is not None:
                    likelihood *= soft.likelihood(float(value))
            # the largest factor is rescaled away: densities of bytes-valued
            # observations are tiny numbers and only their ratios matter
            peak = likelihood.max()
            posterior = f.belief * (likelihood / peak if peak > 0 else likelihood)
            total = posterior.sum()
            if total > IMPOSSIBLE_EVIDENCE:
                f.belief = posterior / total
            else:
                f.rejected_updates += 1
        d = f.decision()
        return PluginEstimate(d.posterior, d.p_failure, d.detection, d.diagnosis)
