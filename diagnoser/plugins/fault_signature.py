"""Fault-signature (FS) reference method of the paper (sections II and IV).

A fault signature is "a vector of symptoms for each defined failure"; the
current observations are matched against the signatures by a diagnostic rule
in propositional logic over the discretised symbols, "designed to maximize
the reliability of the estimates" (section IV). Like QBFD, the FS approach
"shares the same implementation of the discretization process" (IV-C): a raw
value is grounded to the bin (level) of the compiled model that contains it.

The rules are derived from the same compiled model as the DBN, so both
methods use exactly the same a-priori knowledge; see
:class:`FaultSignaturePlugin` for the rules and the matching semantics.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
from pydantic import Field

from qbfd.common.compiled import CompiledModel
from qbfd.diagnoser.plugins.base import DiagnosisPlugin, PluginEstimate, PluginSettings, estimate_from_posterior

#: A CPT entry counts as "expected" when it is at least 1/K minus this, so a
#: uniform row renormalised with round-off still reads as "no constraint".
EXPECTED_TOLERANCE = 1e-9


class FaultSignatureSettings(PluginSettings):
    """Settings of the fault-signature method."""

    #: How long (seconds) the last symbol of an observation is used as if
    #: present: the agent's maximum sampling interval. Older symbols are unknown.
    hold_seconds: float = Field(default=5.0, ge=0.0, allow_inf_nan=False)


def expected_levels(model: CompiledModel) -> list[list[frozenset[int] | None]]:
    """E(s, o) per state and observation: the levels holding at least 1/K of the row's mass.

    ``None`` when every level is expected (an ``any`` effect, a uniform
    row): such an observation is no literal of the state's signature.
    """
    out: list[list[frozenset[int] | None]] = []
    for s in range(model.n_states):
        row: list[frozenset[int] | None] = []
        for o in model.observations:
            k = o.n_bins
            chosen = frozenset(int(i) for i in np.flatnonzero(o.cpt[s] >= 1.0 / k - EXPECTED_TOLERANCE))
            row.append(None if len(chosen) == k else chosen)
        out.append(row)
    return out


class FaultSignaturePlugin(DiagnosisPlugin):
    """Fault-signature matching with propositional rules (paper, sections II and IV).

    Rules
        For state ``s`` and observation ``o`` the expected level set is
        ``E(s,o) = {k : cpt[s][k] >= 1/K}``: the levels the qualitative effect
        put its ``1 - noise`` mass on (a learned failure-free row: the levels
        seen at least as often as under a uniform row). A uniform row (effect
        ``any``) expects every level and is no constraint. The signature of
        ``s`` is the conjunction over the constrained observations of the
        literal ``level(o) ∈ E(s,o)``. The failure-free state has a signature
        too (its normal levels), so "ok" is a positive diagnosis, not the
        absence of one.

    Missing evidence
        The last symbol received for an observation is held for at most
        ``hold_seconds`` (the agent's maximum sampling interval, default 5 s)
        and used as if present; its age grows by each step's ``dt``. An
        observation older than that, or never seen, is *unknown*: its literals
        are neither true nor false. A rule is evaluated over its known
        literals only; a rule with no known literal does not match. Values
        that are None or not finite (NaN, ±inf) are missing; names the model
        does not know are ignored.

    Matching (three-valued)
        A rule *matches* when none of its known literals is false and at
        least one is true. Its *specificity* is the number of satisfied
        literals. Partial matches (some literal false) never count: the
        signature logic only concludes what the evidence entails, which is
        what "maximise the reliability of the estimates" asks for.

    Several matches
        The most specific matching rule wins. A remaining tie (equally many
        satisfied literals, i.e. the known evidence does not discriminate the
        tied states) is decided, in this order, by: (1) the previous decision
        if it is among the tied (the evidence gives no reason to change);
        (2) the failure-free state if it is among the tied (no alarm on
        evidence that fits normal operation as well as a failure; this
        favours ok only when ok's own rule matches); (3) the first tied state
        in model order. Since the ok state is ``states[0]``, (2) is (3)
        applied to ok; it is stated for clarity.

    No match
        When no rule matches, the previous decision is kept: a signature
        approach does not jump on evidence it cannot explain. The initial
        decision is the failure-free state.

    The posterior is crisp: 1.0 on the decision. ``last_matches`` holds the
    matching states with their specificity after each step, for inspection.
    """

    name = "fault_signature"
    Settings = FaultSignatureSettings

    def __init__(self, model: CompiledModel, settings: Mapping[str, Any] | None = None):
        super().__init__(model, settings)
        self.hold_seconds = float(self.settings.hold_seconds)
        self.expected = expected_levels(model)
        #: observation index -> [bin, age in seconds] of the last symbol still held
        self.held: dict[int, list[float]] = {}
        self.previous: int = 0
        self.last_matches: dict[str, int] = {}

    # ------------------------------------------------------------ evidence
    def _receive(self, evidence: Mapping[str, float] | None, dt: float) -> None:
        age = max(0.0, float(dt)) if not math.isnan(float(dt)) else 0.0
        for entry in self.held.values():
            entry[1] += age
        for name, value in (evidence or {}).items():
            i = self.model.observation_index(name)
            if i is None or value is None:
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                continue
            if not math.isfinite(v):
                continue
            self.held[i] = [self.model.observations[i].bin(v), 0.0]
        for i in [i for i, (_, a) in self.held.items() if a > self.hold_seconds]:
            del self.held[i]

    def known_symbols(self) -> dict[str, int]:
        """The symbols (bin indices) currently used as present, by observation name."""
        return {self.model.observations[i].name: int(b) for i, (b, _) in sorted(self.held.items())}

    # ------------------------------------------------------------ matching
    def _matches(self) -> dict[int, int]:
        """Matching states (index) and their specificity (satisfied literals)."""
        out: dict[int, int] = {}
        for s, signature in enumerate(self.expected):
            satisfied = 0
            violated = False
            for i, (b, _) in self.held.items():
                allowed = signature[i]
                if allowed is None:
                    continue
                if int(b) in allowed:
                    satisfied += 1
                else:
                    violated = True
                    break
            if not violated and satisfied > 0:
                out[s] = satisfied
        return out

    def _decide(self, matches: dict[int, int]) -> int:
        if not matches:
            return self.previous
        best = max(matches.values())
        tied = [s for s, n in matches.items() if n == best]
        if self.previous in tied:
            return self.previous
        if 0 in tied:
            return 0
        return min(tied)

    def step(self, evidence: Mapping[str, float] | None, dt: float) -> PluginEstimate:
        self._receive(evidence, dt)
        matches = self._matches()
        self.last_matches = {self.states[s]: n for s, n in sorted(matches.items())}
        self.previous = self._decide(matches)
        decision = self.states[self.previous]
        return estimate_from_posterior(self.states, {decision: 1.0})

    # ------------------------------------------------------------ snapshot
    def snapshot(self) -> dict[str, Any]:
        return {
            "previous": self.states[self.previous],
            "held": {self.model.observations[i].name: [int(b), float(a)] for i, (b, a) in sorted(self.held.items())},
        }

    def restore(self, snapshot: Mapping[str, Any]) -> None:
        previous = snapshot.get("previous")
        if previous not in self.states:
            raise ValueError(f"snapshot decision {previous!r} is not a state of the model {self.states}")
        held_in = snapshot.get("held", {})
        if not isinstance(held_in, Mapping):
            raise ValueError(f"snapshot 'held' must map observation names to [bin, age], got {held_in!r}")
        held: dict[int, list[float]] = {}
        for name, entry in held_in.items():
            i = self.model.observation_index(name)
            if i is None:
                raise ValueError(f"snapshot holds unknown observation {name!r} (known: {self.model.observation_names})")
            try:
                b, a = entry
                b_i, a_f = int(b), float(a)
            except (TypeError, ValueError):
                raise ValueError(f"snapshot entry for {name!r} must be [bin, age], got {entry!r}") from None
            if not 0 <= b_i < self.model.observations[i].n_bins or b_i != b:
                raise ValueError(f"snapshot bin {b!r} of {name!r} outside 0..{self.model.observations[i].n_bins - 1}")
            if not math.isfinite(a_f) or a_f < 0:
                raise ValueError(f"snapshot age {a!r} of {name!r} is not a non-negative number")
            if a_f <= self.hold_seconds:
                held[i] = [b_i, a_f]
        self.previous = self.states.index(previous)
        self.held = held
        self.last_matches = {}
