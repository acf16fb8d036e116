"""Forward filtering of the QBFD Dynamic Bayesian Network (paper, section III).

The network has one root-cause node FT per time slice (single fault, eq. 7),
observation nodes that depend only on FT of their own slice (eq. 8, 9, 12)
and a first-order Markov transition with the zero pattern of eq. (14). Exact
forward filtering is then, for every slice::

    predicted = transitionᵀ · belief                (predict, eq. 11)
    belief    ∝ predicted · Π_o cpt_o[:, bin(o)]    (update, one factor per present observation)

Missing evidence contributes no factor. Detection is MAP over
{ok, failure} with P(failure) the sum over failure states (eq. 10);
diagnosis is the MAP root cause.

Numerics: the belief is normalised after every update, so it never drifts or
underflows. Likelihoods are multiplied in float64; with the compiled models'
smallest CPT entries (a few 1e-3) a product of even 50 observations stays far
above the float64 range limit. Evidence that is impossible under every state
(a likelihood of exactly zero, possible only with hand-written CPT rows
containing zeros) is discarded for that slice and counted in
``rejected_updates``, because normalising 0/0 would destroy the belief.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from qbfd.common.compiled import CompiledModel

#: Below this total likelihood the evidence is treated as impossible (see module docstring).
IMPOSSIBLE_EVIDENCE = 1e-300


@dataclass(frozen=True)
class Decision:
    """MAP decisions taken from one belief (eq. 10)."""

    posterior: dict[str, float]
    p_failure: float
    detection: str  # "ok" | "failure"
    diagnosis: str  # MAP root cause, the ok state's name when none


def decide(model: CompiledModel, belief: np.ndarray) -> Decision:
    """MAP detection and diagnosis of a belief vector.

    ``p_failure`` is the sum over failure states; a tie between ok and
    failure is decided as failure (default to alarm).
    """
    p_failure = float(1.0 - belief[0]) if belief.size else 1.0
    p_failure = min(1.0, max(0.0, p_failure))
    return Decision(
        posterior={s: float(p) for s, p in zip(model.states, belief)},
        p_failure=p_failure,
        detection="failure" if p_failure >= 0.5 else "ok",
        diagnosis=model.states[int(np.argmax(belief))],
    )


class TransitionPower:
    """The one-slice transition raised to a real number of slices, T^x.

    The live service steps a component whenever evidence arrives, so the
    elapsed time is rarely a whole number of slices. T is diagonalised once
    (T = V diag(λ) V⁻¹) and T^x = V diag(λ^x) V⁻¹. The eq. (14) chain is a star
    around the ok state, hence reversible, so its eigenvalues are real; with
    per-slice probabilities below one half they are also positive and λ^x is
    well defined. A fractional power of a stochastic matrix need not be
    stochastic: where eq. (14) has zeros (no failure-to-failure transition)
    T^x has tiny negative entries, which are clipped and the rows
    renormalised, so T^½·T^½ equals T only to about the size of those
    entries (3e-4 for r = 0.1). For a matrix where that fails (complex or
    non-positive eigenvalues, possible in a hand-written compiled model) only
    whole slices can be applied: :meth:`advance` carries the remaining
    fraction to the next step, so many short steps still add up to the right
    number of transitions.
    """

    def __init__(self, transition: np.ndarray):
        self.transition = np.asarray(transition, dtype=float)
        eigvals, eigvecs = np.linalg.eig(self.transition)
        self.fractional = bool(
            np.all(np.abs(eigvals.imag) < 1e-12) and np.all(eigvals.real > 1e-12)
        )
        if self.fractional:
            self._eigvals = eigvals.real
            self._v = eigvecs.real
            self._v_inv = np.linalg.inv(self._v)

    def advance(self, belief: np.ndarray, slices: float, carry: float = 0.0) -> tuple[np.ndarray, float]:
        """``belief`` moved on by ``slices``; returns it and the fraction still to apply later.

        The carry is always 0 when fractional powers exist.
        """
        if self.fractional:
            # the same arithmetic as the batched form, so both agree to the last bit
            return self.apply(belief[None, :], np.array([slices]))[0], 0.0
        total = carry + max(0.0, slices)
        whole = int(total)
        if whole:
            belief = belief @ np.linalg.matrix_power(self.transition, whole)
        return belief, total - whole

    def matrix(self, slices: float) -> np.ndarray:
        """T^slices (a stochastic matrix; rows renormalised against round-off)."""
        if slices == 1.0:
            return self.transition
        if not self.fractional or float(slices).is_integer():
            return np.linalg.matrix_power(self.transition, max(0, int(round(slices))))
        m = (self._v * self._eigvals**slices) @ self._v_inv
        m = np.clip(m, 0.0, None)
        return m / m.sum(axis=1, keepdims=True)

    def apply(self, belief: np.ndarray, slices: np.ndarray) -> np.ndarray:
        """Rows of ``belief`` (m, S) each advanced by its own number of slices (m,)."""
        slices = np.asarray(slices, dtype=float)
        if not self.fractional:
            # whole slices only (no carry kept per row here): rounded
            return np.stack([b @ np.linalg.matrix_power(self.transition, max(0, int(round(x)))) for b, x in zip(belief, slices)])
        out = ((belief @ self._v) * self._eigvals[None, :] ** slices[:, None]) @ self._v_inv
        out = np.clip(out, 0.0, None)
        return out / out.sum(axis=1, keepdims=True)


class QbfdFilter:
    """Exact forward filter of one component.

    Parameters
    ----------
    model:
        The compiled DBN.

    Attributes
    ----------
    belief:
        P(FT_t | evidence up to t), shape (S,); starts at ``model.prior``.
    steps:
        Number of predict steps taken.
    rejected_updates:
        Updates discarded because the evidence was impossible under every state.
    """

    def __init__(self, model: CompiledModel):
        self.model = model
        self.belief = model.prior.astype(float).copy()
        self.steps = 0
        self.rejected_updates = 0
        # belief @ T is transitionᵀ · belief: row i of T is where state i goes
        self._transition = model.transition.astype(float)
        self._power: TransitionPower | None = None  # built on first fractional step
        self._carry = 0.0  # slices not yet applied (only without fractional powers)

    def predict(self, slices: float = 1.0) -> None:
        """Advance ``slices`` time slices: belief ← (T^slices)ᵀ · belief."""
        if slices == 1.0 and not self._carry:
            self.belief = self.belief @ self._transition
        else:
            if self._power is None:
                self._power = TransitionPower(self._transition)
            self.belief, self._carry = self._power.advance(self.belief, slices, self._carry)
        self.steps += 1

    def update(self, evidence: Mapping[str, float]) -> None:
        """Condition on the present observations (absent ones carry no factor).

        Names the model does not know carry no information about its root
        causes and are ignored; the caller decides whether that is an error.
        """
        likelihood = np.ones(self.model.n_states)
        for name, value in evidence.items():
            i = self.model.observation_index(name)
            if i is None or value is None:
                continue
            likelihood *= self.model.observations[i].likelihood(value)
        posterior = self.belief * likelihood
        total = posterior.sum()
        if total <= IMPOSSIBLE_EVIDENCE:
            self.rejected_updates += 1
            return
        self.belief = posterior / total

    def step(self, evidence: Mapping[str, float] | None = None, slices: float = 1.0) -> Decision:
        """Predict over ``slices`` slices, then update with ``evidence`` (None: predict only)."""
        self.predict(slices)
        if evidence:
            self.update(evidence)
        return self.decision()

    def decision(self) -> Decision:
        return decide(self.model, self.belief)

    def reset(self) -> None:
        self.belief = self.model.prior.astype(float).copy()
        self.steps = 0
        self.rejected_updates = 0


class BatchedQbfdFilter:
    """Many components of the same model stepped at once with numpy.

    Evidence is given as bin indices, shape (m, O) in the order of
    ``model.observations``, with -1 for a missing observation. The CPTs are
    stacked into one gather table of shape (O, K_max + 1, S) whose last
    "bin" is a row of ones, so a missing observation multiplies by 1 and one
    fancy-indexing gather gives every likelihood factor.

    Attributes
    ----------
    belief:
        Shape (n, S), one row per component.
    rejected_updates:
        Per component, updates discarded as impossible evidence.
    """

    MISSING = -1

    def __init__(self, model: CompiledModel, n: int):
        self.model = model
        self.belief = np.tile(model.prior.astype(float), (n, 1))
        self.rejected_updates = np.zeros(n, dtype=np.int64)
        n_obs = len(model.observations)
        k_max = max((o.n_bins for o in model.observations), default=0)
        table = np.ones((n_obs, k_max + 1, model.n_states))
        for i, o in enumerate(model.observations):
            table[i, : o.n_bins, :] = o.cpt.T
            # bins an observation does not have are unreachable: its own
            # binning never produces them
        self._table = table
        self._missing_bin = k_max
        self._obs_index = np.arange(n_obs)
        self._transition = model.transition.astype(float)
        self._power = TransitionPower(self._transition)

    @property
    def n(self) -> int:
        return int(self.belief.shape[0])

    def bins(self, values: np.ndarray) -> np.ndarray:
        """Raw values (m, O), NaN for missing, to bin indices with -1 for missing."""
        values = np.asarray(values, dtype=float)
        out = np.full(values.shape, self.MISSING, dtype=np.int64)
        for i, o in enumerate(self.model.observations):
            col = values[:, i]
            present = ~np.isnan(col)
            out[present, i] = o.bins(col[present])
        return out

    def step(self, bins: np.ndarray, rows: np.ndarray | None = None, slices: np.ndarray | None = None) -> None:
        """Predict and update the components ``rows`` (all when None) with ``bins``.

        ``slices`` (m,) gives each row's elapsed time in slices (one each when None).
        """
        sel = slice(None) if rows is None else rows
        if slices is None:
            predicted = self.belief[sel] @ self._transition
        else:
            predicted = self._power.apply(self.belief[sel], slices)
        gather = np.where(bins < 0, self._missing_bin, bins)
        likelihood = self._table[self._obs_index, gather].prod(axis=1)  # (m, S)
        posterior = predicted * likelihood
        total = posterior.sum(axis=1, keepdims=True)
        impossible = total[:, 0] <= IMPOSSIBLE_EVIDENCE
        if impossible.any():
            posterior[impossible] = predicted[impossible]
            total[impossible] = predicted[impossible].sum(axis=1, keepdims=True)
            idx = np.arange(self.n)[sel][impossible]
            self.rejected_updates[idx] += 1
        self.belief[sel] = posterior / total

    def predict(self, rows: np.ndarray | None = None, slices: np.ndarray | None = None) -> None:
        """Predict-only step of ``rows``, one slice each or ``slices`` (m,) each."""
        sel = slice(None) if rows is None else rows
        if slices is None:
            self.belief[sel] = self.belief[sel] @ self._transition
        else:
            self.belief[sel] = self._power.apply(self.belief[sel], slices)

    def p_failure(self) -> np.ndarray:
        return 1.0 - self.belief[:, 0]

    def diagnosis_index(self) -> np.ndarray:
        return np.argmax(self.belief, axis=1)
