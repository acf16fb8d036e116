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

import threading
from dataclasses import dataclass
from typing import Mapping, Sequence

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
    return _decision(model.states, belief.tolist(), min(1.0, max(0.0, p_failure)), int(np.argmax(belief)))


def _decision(states: Sequence[str], posterior: Sequence[float], p_failure: float, most_likely: int) -> Decision:
    """The decision rule of :func:`decide`, from what a batch computed already (see :func:`step_filters`)."""
    return Decision(
        posterior=dict(zip(states, posterior)),
        p_failure=p_failure,
        detection="failure" if p_failure >= 0.5 else "ok",
        diagnosis=states[most_likely],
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
            order = np.argsort(-eigvals.real)  # the unit eigenvalue first, equal ones side by side
            self._eigvals = eigvals.real[order]
            self._v = eigvecs.real[:, order]
            self._v_inv = np.linalg.inv(self._v)
            self._v_t = np.ascontiguousarray(self._v.T)
            # apply raises each distinct λ < 1 to the power once, as exp(x·ln λ)
            # (numpy's exp is vectorised, its pow is not): causes with the same
            # mtbf and mttr share an eigenvalue, and the unit one needs no power
            self._runs: list[tuple[int, int]] = []  # eigenvalue indices [start, stop) sharing one λ < 1
            start = 0
            while start < len(order):
                stop = start + 1
                while stop < len(order) and self._eigvals[start] - self._eigvals[stop] <= 1e-14:
                    stop += 1
                if 1.0 - self._eigvals[start] > 1e-14:
                    self._runs.append((start, stop))
                start = stop
            self._run_logs = np.log([self._eigvals[a] for a, _ in self._runs]).reshape(-1, 1)
        self._work = np.empty(0)  # scratch of apply, grown to the largest batch seen

    def advance(self, belief: np.ndarray, slices: float, carry: float = 0.0) -> tuple[np.ndarray, float]:
        """``belief`` moved on by ``slices``; returns it and the fraction still to apply later.

        The carry is always 0 when fractional powers exist.
        """
        if self.fractional:
            # the same arithmetic as the batched form, so both agree to round-off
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

    def apply(
        self, belief: np.ndarray, slices: np.ndarray, out: np.ndarray | None = None, normalise: bool = True
    ) -> np.ndarray:
        """Rows of ``belief`` (m, S) each advanced by its own number of slices (m,).

        ``out`` (m, S), not ``belief`` itself, spares an allocation. With
        ``normalise=False`` the rows are clipped but left unnormalised (each
        sums to 1 within the clipped negative entries): enough for a caller
        that normalises after multiplying by a likelihood anyway.
        """
        slices = np.asarray(slices, dtype=float)
        if not self.fractional:
            # whole slices only (no carry kept per row here): rounded
            moved = np.stack([b @ np.linalg.matrix_power(self.transition, max(0, int(round(x)))) for b, x in zip(belief, slices)])
            if out is None:
                return moved
            out[...] = moved
            return out
        m, s = belief.shape
        if out is None:
            out = np.empty((m, s))
        k = len(self._runs)
        if self._work.size < (k + s) * m:
            self._work = np.empty((k + s) * m)
        # ((belief · V) ∘ λ^x) · V⁻¹, the (·, m) intermediates laid out so that
        # every element-wise loop runs along m: numpy's loops over rows of S
        # elements cost twice as much
        powers = self._work[: k * m].reshape(k, m)
        np.multiply(self._run_logs, slices, out=powers)
        np.exp(powers, out=powers)
        eigen = self._work[k * m : (k + s) * m].reshape(s, m)
        np.matmul(self._v_t, belief.T, out=eigen)
        for (start, stop), power in zip(self._runs, powers):
            eigen[start:stop] *= power
        np.matmul(eigen.T, self._v_inv, out=out)
        np.maximum(out, 0.0, out=out)
        if normalise:
            out /= (out @ np.ones(s))[:, None]
        return out


#: Most distinct transitions whose powers are kept per thread (see :func:`shared_power`).
SHARED_POWERS = 64
_powers = threading.local()


def shared_power(transition: np.ndarray) -> TransitionPower:
    """The :class:`TransitionPower` of ``transition``, one per distinct matrix and thread.

    Every component of a model spec has the same transition (it comes from
    the causes' mtbf and mttr, not from the learned baseline), so the
    diagonalisation is done once, not at every compile of every component,
    and the batched step (:func:`step_filters`) finds the rows it can
    advance together by it. Per thread, because ``apply`` keeps a scratch
    array.
    """
    cache: dict[bytes, TransitionPower] | None = getattr(_powers, "cache", None)
    if cache is None:
        cache = _powers.cache = {}
    t = np.ascontiguousarray(transition, dtype=float)
    key = t.tobytes() + bytes(str(t.shape), "ascii")
    power = cache.get(key)
    if power is None:
        if len(cache) >= SHARED_POWERS:
            del cache[next(iter(cache))]  # the oldest: models change seldom
        power = cache[key] = TransitionPower(t)
    return power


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
            self.belief, self._carry = self.power.advance(self.belief, slices, self._carry)
        self.steps += 1

    @property
    def power(self) -> TransitionPower:
        if self._power is None:
            self._power = shared_power(self._transition)
        return self._power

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


def step_filters(
    filters: Sequence[QbfdFilter], evidence: Sequence[Mapping[str, float] | None], slices: Sequence[float]
) -> list[Decision]:
    """:meth:`QbfdFilter.step` of many filters, each with its own evidence and elapsed slices, at once.

    The live service's burst of observations: components of different
    learned baselines (their own bins and CPTs), mostly of the same
    transition. Rows sharing a transition are predicted with one call of
    :meth:`TransitionPower.apply` (per-row elapsed time); each row's CPT
    columns are looked up as in :meth:`QbfdFilter.update` and multiplied
    with one ``np.multiply.reduceat``; normalising and deciding are
    vectorised. The result equals stepping each filter on its own to
    round-off. A filter without fractional powers (a hand-written
    transition), or with whole slices still carried, is stepped on its own.
    """
    decisions: list[Decision | None] = [None] * len(filters)
    # all or none: should a row raise (a value that is not a number), every filter is put back as it was,
    # so that the caller may step each on its own without stepping any twice (a step replaces the
    # belief array, it never writes into it)
    saved = [(f.belief, f.steps, f.rejected_updates, f._carry) for f in filters]
    try:
        groups: dict[int, list[int]] = {}
        for i, f in enumerate(filters):
            power = f.power
            if power.fractional and not f._carry:
                groups.setdefault(id(power), []).append(i)
            else:
                decisions[i] = f.step(evidence[i], slices[i])
        for rows in groups.values():
            if len(rows) == 1:
                i = rows[0]
                decisions[i] = filters[i].step(evidence[i], slices[i])
                continue
            _step_together([filters[i] for i in rows], [evidence[i] for i in rows], [slices[i] for i in rows],
                           decisions, rows)
    except BaseException:
        for f, (belief, steps, rejected, carry) in zip(filters, saved):
            f.belief, f.steps, f.rejected_updates, f._carry = belief, steps, rejected, carry
        raise
    return decisions  # type: ignore[return-value]


def _step_together(filters: list[QbfdFilter], evidence: list[Mapping[str, float] | None], slices: list[float],
                   decisions: list[Decision | None], rows: list[int]) -> None:
    """Rows of one transition (see :func:`step_filters`); their decisions into ``decisions[rows]``."""
    power = filters[0].power
    s = filters[0].belief.shape[0]
    m = len(filters)
    predicted = power.apply(np.array([f.belief for f in filters]), np.array(slices, dtype=float), normalise=False)
    # every row starts with a factor of ones, so that a row without evidence has a segment too
    ones = np.ones(s)
    columns: list[np.ndarray] = []
    starts = np.empty(m, dtype=np.intp)
    for r, (f, ev) in enumerate(zip(filters, evidence)):
        starts[r] = len(columns)
        columns.append(ones)
        if ev:
            model = f.model
            index, observations = model._index, model.observations
            for name, value in ev.items():
                i = index.get(name)
                if i is not None and value is not None:
                    columns.append(observations[i].likelihood(value))
    posterior = predicted * np.multiply.reduceat(np.array(columns), starts, axis=0)
    total = posterior.sum(axis=1)
    if total.min() <= IMPOSSIBLE_EVIDENCE:  # only with zeros in hand-written CPTs: that update is discarded
        impossible = np.flatnonzero(total <= IMPOSSIBLE_EVIDENCE)
        posterior[impossible] = predicted[impossible]
        total[impossible] = predicted[impossible].sum(axis=1)
        for r in impossible:
            filters[r].rejected_updates += 1
    posterior /= total[:, None]
    p_failure = np.clip(1.0 - posterior[:, 0], 0.0, 1.0).tolist()
    diagnosis = posterior.argmax(axis=1).tolist()
    for r, (f, values) in enumerate(zip(filters, posterior.tolist())):
        # a row of its own, not a view: a view would keep the whole batch alive
        f.belief = np.array(values)
        f.steps += 1
        decisions[rows[r]] = _decision(f.model.states, values, p_failure[r], diagnosis[r])


#: Largest joint likelihood table of a batched filter, in bytes (see BatchedQbfdFilter).
JOINT_TABLE_BYTES = 32 << 20


class BatchedQbfdFilter:
    """Many components of the same model stepped at once with numpy.

    Evidence is given as bin indices, shape (m, O) in the order of
    ``model.observations``, with -1 for a missing observation. A bin must be
    -1 or one its observation has (what :meth:`bins` and the observation's
    own binning give): others are not checked, since checking would cost a
    fifth of a step, and give wrong likelihoods or an IndexError.

    The likelihood of a row's observations is one table lookup per group of
    observations. Observations are grouped, in order, so that each group's
    joint table, one row per combination of its bins and "missing"
    (Π (K_i + 1) rows of S likelihoods, a missing observation's factor being
    1), takes at most ``max_table_bytes``. A combination's row is
    Σ (bin_i + 1)·stride_i, one integer product of the bins with the
    strides. The generic model's ten observations make one table of 455,625
    rows (18 MB); one lookup per component from it measured faster than two
    from tables of 1,875 and 243 rows, and some forty times faster than ten
    lookups and their product. A smaller limit saves memory where there are
    many instances.

    ``step`` keeps its scratch arrays between calls; an instance is not for
    several threads at once.

    Attributes
    ----------
    belief:
        Shape (n, S), one row per component.
    rejected_updates:
        Per component, updates discarded as impossible evidence.
    """

    MISSING = -1

    def __init__(self, model: CompiledModel, n: int, max_table_bytes: int = JOINT_TABLE_BYTES):
        self.model = model
        self.belief = np.tile(model.prior.astype(float), (n, 1))
        self.rejected_updates = np.zeros(n, dtype=np.int64)
        s = model.n_states
        max_rows = max_table_bytes // (8 * s)
        groups: list[list[int]] = [[]]
        size = 1
        for i, o in enumerate(model.observations):
            if groups[-1] and size * (o.n_bins + 1) > max_rows:
                groups.append([])
                size = 1
            groups[-1].append(i)
            size *= o.n_bins + 1
        #: per group: the joint table (rows, S), the strides (O,) and their sum (slot = bin + 1)
        self._lookups: list[tuple[np.ndarray, np.ndarray, int]] = []
        for members in groups:
            table = np.ones((1, s))
            strides = np.zeros(len(model.observations), dtype=np.int64)
            for i in members:
                o = model.observations[i]
                factors = np.vstack([np.ones(s), o.cpt.T])  # slot 0: missing, slot k + 1: bin k
                table = (table[:, None, :] * factors[None, :, :]).reshape(-1, s)
                strides[members[: members.index(i)]] *= o.n_bins + 1
                strides[i] = 1
            # C order: the transposed CPTs would leave each row's S values strided
            self._lookups.append((np.ascontiguousarray(table), strides, int(strides.sum())))
        self._transition = model.transition.astype(float)
        self._power = shared_power(self._transition)
        self._ones = np.ones(s)
        self._work = np.empty(0)  # the posterior of step, grown to the largest batch seen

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
        bins = np.asarray(bins)
        belief = self.belief if rows is None else self.belief.take(rows, axis=0)
        m, s = belief.shape
        if not m:
            return
        if self._work.size < m * s:
            self._work = np.empty(max(m, self.n) * s)
        posterior = self._work[: m * s].reshape(m, s)
        if slices is None:
            np.matmul(belief, self._transition, out=posterior)
        else:
            # left unnormalised: dividing by the total below normalises it as well
            self._power.apply(belief, slices, out=posterior, normalise=False)
        for table, strides, offset in self._lookups:
            combination = bins @ strides
            combination += offset
            posterior *= table.take(combination, axis=0)
        total = posterior @ self._ones
        if total.min() <= IMPOSSIBLE_EVIDENCE:  # only with zeros in hand-written CPTs
            impossible = np.flatnonzero(total <= IMPOSSIBLE_EVIDENCE)
            if slices is None:
                predicted = belief[impossible] @ self._transition
            else:
                predicted = self._power.apply(belief[impossible], np.asarray(slices, dtype=float)[impossible])
            posterior[impossible] = predicted
            total[impossible] = predicted @ self._ones
            self.rejected_updates[impossible if rows is None else np.asarray(rows)[impossible]] += 1
        if rows is None:
            np.divide(posterior, total[:, None], out=self.belief)
        else:
            posterior /= total[:, None]
            self.belief[rows] = posterior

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
