"""Multi-Model Adaptive Estimation (MMAE), the model-based reference of the paper.

Section II: "each system failure is modeled as a separate Kalman filter. The
residual between the estimates of a model and the real process behavior is
used as an indicator for failure identification"; section IV compares QBFD
with an MMAE implementation [5]. Here the bank of Kalman filters is written
in numpy and its process models are derived from the same compiled
cause-effect model as the DBN, so the three methods share one a-priori
knowledge; see :class:`MmaePlugin` for the model.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
from pydantic import Field

from qbfd.common.compiled import CompiledModel, CompiledObservation
from qbfd.common.errors import ConfigError
from qbfd.diagnoser.dbn import TransitionPower
from qbfd.diagnoser.plugins.base import DiagnosisPlugin, PluginEstimate, PluginSettings, estimate_from_posterior

#: Variance floor, relative: no hypothesis' variance of an observation is
#: below ``VARIANCE_FLOOR_FRACTION * scale**2``, where ``scale`` is the
#: observation's magnitude (largest |bin centre| or bin width). A standard
#: deviation of at least 1e-6 of the magnitude stays far above float64
#: resolution at that magnitude, whatever the unit (bytes or %).
VARIANCE_FLOOR_FRACTION = 1e-12
#: Absolute variance floor, for an observation whose scale underflows.
VARIANCE_FLOOR_MIN = 1e-300
#: Readings are clipped to the observation's range widened by this many
#: times its largest bin width on each side. The order of the hypotheses'
#: distances is kept (a higher reading stays closer to a higher level), but
#: squares can no longer overflow.
CLIP_WIDTHS = 1e6
#: Cap of one normalised squared innovation, so a log-likelihood summed
#: over any realistic number of observations stays finite.
MAX_NIS = 1e200
#: More elapsed slices than this are treated as this many (the chain and
#: the filters are at their stationary values long before).
MAX_SLICES = 1e6

_LOG_2PI = math.log(2.0 * math.pi)


class MmaeSettings(PluginSettings):
    """Settings of the MMAE bank."""

    #: Per-slice mean reversion of the hidden level of each observation.
    phi: float = Field(default=0.9, gt=0.0, lt=1.0, allow_inf_nan=False)
    #: Share of an observation's variance under a hypothesis that is
    #: (slowly varying) process; the rest is measurement noise.
    process_share: float = Field(default=0.5, gt=0.0, lt=1.0, allow_inf_nan=False)
    #: Lower bound of every hypothesis probability, so a hypothesis can come back.
    floor: float = Field(default=1e-6, gt=0.0, lt=1.0, allow_inf_nan=False)


def bin_centres_widths(obs: CompiledObservation) -> tuple[np.ndarray, np.ndarray]:
    """Centre and width of every bin; unbounded outer bins take the inner neighbour's width.

    Uses :meth:`CompiledObservation.bin_width` (1.0 for a model with a single
    edge); an outer bin's centre is its edge -/+ half that width.
    """
    e = np.asarray(obs.edges, dtype=np.float64)
    k = obs.n_bins
    widths = np.array([obs.bin_width(i) for i in range(k)], dtype=np.float64)
    centres = np.empty(k, dtype=np.float64)
    if len(e) == 0:  # one bin, no edges: nothing to discriminate
        centres[:] = 0.0
        widths[:] = 1.0
        return centres, widths
    centres[0] = e[0] - widths[0] / 2.0
    centres[-1] = e[-1] + widths[-1] / 2.0
    if k > 2:
        centres[1:-1] = (e[:-1] + e[1:]) / 2.0
    return centres, widths


def floor_probabilities(p: np.ndarray, floor: float) -> np.ndarray:
    """Normalise ``p``, then raise every entry to at least ``floor``, keeping the floor exact.

    Entries below the floor are set to it and the others share what is left
    in proportion; repeated while rescaling pushes another entry below (at
    most ``len(p)`` rounds, since the set of floored entries only grows).
    Requires ``len(p) * floor < 1``, so some entry always stays free.
    """
    p = np.clip(np.asarray(p, dtype=np.float64), 0.0, None)
    total = p.sum()
    p = p / total if np.isfinite(total) and total > 0 else np.full(p.shape, 1.0 / p.size)
    low = np.zeros(p.shape, dtype=bool)
    while True:
        grown = low | (p < floor)
        if (grown == low).all():
            return p
        low = grown
        free = ~low
        rest = 1.0 - floor * low.sum()
        mass = p[free].sum()
        p[low] = floor
        p[free] = p[free] * (rest / mass) if mass > 0 else rest / free.sum()


class MmaePlugin(DiagnosisPlugin):
    """A bank of Kalman filters, one per hypothesis (paper, sections II and IV; MMAE [5]).

    Hypotheses
        The failure-free state and every root cause of the compiled model.

    Process model of a hypothesis ``h``
        Each observation ``o`` is a noisy measurement of a hidden level that
        reverts to the level the cause-effect model expects. With ``c_k`` and
        ``w_k`` the centre and width of bin ``k`` (an unbounded outer bin: the
        inner neighbour's width, centre at edge -/+ half of it; a single edge:
        width 1.0 around it)::

            mu[h,o]  = sum_k cpt[h,k] * c_k
            var[h,o] = sum_k cpt[h,k] * ((c_k - mu)^2 + w_k^2 / 12)

        i.e. the mean and variance of a value spread uniformly within the bins
        the CPT row weighs. ``var`` is floored at ``VARIANCE_FLOOR_FRACTION``
        times the observation's squared scale (and ``VARIANCE_FLOOR_MIN``).
        The scalar filter of ``(h, o)`` is::

            x_t = mu + phi (x_{t-1} - mu) + w,   Q = (1 - phi^2) * process_share * var
            z_t = x_t + v,                        R = (1 - process_share) * var

        so that in steady state ``z`` has mean ``mu`` and variance ``var``.
        The filters start at the stationary ``x = mu``, ``P = process_share *
        var``. For ``n = dt / slice_seconds`` slices (a real number) the
        prediction is ``x = mu + phi^n (x - mu)``, ``P = phi^(2n) P + (1 -
        phi^(2n)) process_share var`` (Q accumulated over the n slices).

    Missing evidence (incomplete observation vectors)
        Only the observed dimensions are updated and contribute to the
        likelihood; an unobserved dimension is only predicted. Values that are
        None or not finite are missing; unknown names are ignored. Readings
        are clipped to the observation's range widened by ``CLIP_WIDTHS``
        largest bin widths, so values far outside the model's range (memory in
        bytes next to cpu in %) cannot overflow; all arithmetic is float64.

    Hypothesis probabilities
        Each step: mix with the model's transition (``p <- (T^n)^T p``, the
        same eq. (14) chain as QBFD), floor at ``floor`` and renormalise, then
        multiply by the Gaussian innovation likelihoods of the observed
        dimensions (summed log-likelihoods, in log space with log-sum-exp
        normalisation), and floor again, so every probability is always at
        least ``floor`` and a hypothesis can come back when evidence supports
        it. The posterior is these probabilities; detection and diagnosis are
        MAP (:func:`estimate_from_posterior`), so the "model with the minimal
        residual" (section II) wins, weighed by its history.

    Known behaviour
        Every filter of the bank keeps tracking the readings, also under a
        false hypothesis: with the defaults (phi 0.9, process_share 0.5) the
        steady-state Kalman gain is about 0.30 and the predicted level of a
        filter fed a constant reading sits about 73 % of the way from its
        ``mu`` to it, so a persistent mismatch yields only about a tenth of
        the first step's squared residual per step. After a long phase in one
        state a change is therefore found later than from a fresh bank, and a
        hypothesis with a wide variance (an ``any`` effect) can win for a few
        steps. Smaller ``phi`` or ``process_share`` shorten that memory.
        The paper (IV-C) reports MMAE as good for detection but less correct
        for diagnosis with incomplete observation vectors.

    Attributes ``prob`` (S,), ``x`` and ``P`` (S, O), ``mu`` and ``var``
    (S, O) are public for inspection; the observations' order is the model's.
    """

    name = "mmae"
    Settings = MmaeSettings

    def __init__(self, model: CompiledModel, settings: Mapping[str, Any] | None = None):
        super().__init__(model, settings)
        s = self.settings
        self.phi = float(s.phi)
        self.process_share = float(s.process_share)
        self.floor = float(s.floor)
        if self.floor * model.n_states >= 1.0:
            raise ConfigError(
                f"plug-in {self.name!r}: invalid settings: floor: {self.floor} times {model.n_states} states "
                f"must be below 1 (value: {self.floor!r})"
            )
        n_obs = len(model.observations)
        mu = np.zeros((model.n_states, n_obs))
        var = np.ones((model.n_states, n_obs))
        lo = np.zeros(n_obs)
        hi = np.zeros(n_obs)
        for j, o in enumerate(model.observations):
            c, w = bin_centres_widths(o)
            cpt = np.asarray(o.cpt, dtype=np.float64)
            m = cpt @ c
            v = (cpt * ((c[None, :] - m[:, None]) ** 2 + (w**2)[None, :] / 12.0)).sum(axis=1)
            scale = float(max(np.abs(c).max(), w.max()))
            mu[:, j] = m
            var[:, j] = np.maximum(v, max(VARIANCE_FLOOR_FRACTION * scale * scale, VARIANCE_FLOOR_MIN))
            lo[j] = c[0] - w[0] / 2.0 - CLIP_WIDTHS * w.max()
            hi[j] = c[-1] + w[-1] / 2.0 + CLIP_WIDTHS * w.max()
        self.mu = mu
        self.var = var
        self._clip_lo = lo
        self._clip_hi = hi
        self._q_stat = self.process_share * var  # stationary P of the hidden level
        self._r = (1.0 - self.process_share) * var
        self._power = TransitionPower(model.transition)
        self._carry = 0.0  # slices of the mixing not yet applied (only without fractional powers)
        self.reset()

    def reset(self) -> None:
        """Back to the model's prior and stationary filters."""
        self.prob = floor_probabilities(self.model.prior, self.floor)
        self.x = self.mu.copy()
        self.P = self._q_stat.copy()

    # ------------------------------------------------------------ pieces
    def predict(self, slices: float) -> None:
        """Advance hypothesis probabilities and every filter by ``slices`` time slices."""
        n = min(float(slices), MAX_SLICES)
        if n > 0:
            moved, self._carry = self._power.advance(self.prob, n, self._carry)
            self.prob = floor_probabilities(moved, self.floor)
            a = self.phi**n
            self.x = self.mu + a * (self.x - self.mu)
            self.P = a * a * self.P + (1.0 - a * a) * self._q_stat
        else:
            self.prob = floor_probabilities(self.prob, self.floor)

    def _measurement(self, evidence: Mapping[str, float] | None) -> tuple[np.ndarray, np.ndarray]:
        n_obs = len(self.model.observations)
        z = np.zeros(n_obs)
        seen = np.zeros(n_obs, dtype=bool)
        for name, value in (evidence or {}).items():
            j = self.model.observation_index(name)
            if j is None or value is None:
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                continue
            if math.isfinite(v):
                z[j] = min(max(v, self._clip_lo[j]), self._clip_hi[j])
                seen[j] = True
        return z, seen

    def update(self, z: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """Kalman-update the observed columns; returns the log-likelihood per hypothesis."""
        if not seen.any():
            return np.zeros(self.model.n_states)
        x = self.x[:, seen]
        P = self.P[:, seen]
        S = P + self._r[:, seen]
        nu = z[seen][None, :] - x
        d = nu / np.sqrt(S)
        nis = np.minimum(d * d, MAX_NIS)
        gain = P / S
        self.x[:, seen] = x + gain * nu
        self.P[:, seen] = (1.0 - gain) * P
        loglik = -0.5 * (np.log(S) + _LOG_2PI + nis).sum(axis=1)
        log_post = np.log(self.prob) + loglik
        log_post -= log_post.max()
        post = np.exp(log_post)
        self.prob = floor_probabilities(post / post.sum(), self.floor)
        return loglik

    def step(self, evidence: Mapping[str, float] | None, dt: float) -> PluginEstimate:
        self.predict(self.slices(dt))
        z, seen = self._measurement(evidence)
        self.update(z, seen)
        return estimate_from_posterior(self.states, dict(zip(self.states, self.prob.tolist())))

    # ------------------------------------------------------------ snapshot
    def snapshot(self) -> dict[str, Any]:
        return {"prob": self.prob.tolist(), "x": self.x.tolist(), "P": self.P.tolist()}

    def restore(self, snapshot: Mapping[str, Any]) -> None:
        shape = self.mu.shape
        try:
            prob = np.asarray(snapshot["prob"], dtype=np.float64)
            x = np.asarray(snapshot["x"], dtype=np.float64).reshape(shape)
            P = np.asarray(snapshot["P"], dtype=np.float64).reshape(shape)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"snapshot does not fit {shape[0]} hypotheses x {shape[1]} observations: {exc}") from None
        if prob.shape != (self.model.n_states,) or not np.isfinite(prob).all() or (prob < 0).any():
            raise ValueError(f"snapshot probabilities do not fit model states {self.states}: {prob.tolist()}")
        if abs(prob.sum() - 1.0) > 1e-6:
            raise ValueError(f"snapshot probabilities sum to {prob.sum()}, not 1")
        if not np.isfinite(x).all() or not np.isfinite(P).all() or (P <= 0).any():
            raise ValueError("snapshot filter means must be finite and covariances positive")
        self.prob = floor_probabilities(prob / prob.sum(), self.floor)
        self.x = x.copy()
        self.P = P.copy()
