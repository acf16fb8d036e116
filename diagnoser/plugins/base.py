"""The one shape of every diagnosis method.

A plug-in is built from a compiled cause-effect model and its settings
(validated at construction: a bad setting stops start-up, not the first
estimate), then stepped: each step takes the evidence present (or none) and
the time elapsed since the previous step, and returns an estimate. The live
service steps a component as soon as an observation arrives, so ``dt`` is
any positive number of seconds, not a whole time slice.

Plug-ins are pure: they never touch zenoh, clocks or files. The service owns
timing, staleness, error counting and isolation of a plug-in that raises.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

from pydantic import BaseModel, ConfigDict, ValidationError

from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import ConfigError


@dataclass(frozen=True)
class PluginEstimate:
    """What a plug-in concludes after one step.

    ``posterior`` maps every state of the model to its probability (a crisp
    method puts 1 on its decision); ``p_failure`` is P(any failure state);
    ``detection`` is ``"ok"`` or ``"failure"``; ``diagnosis`` the MAP root cause
    (the model's ok state when none).
    """

    posterior: dict[str, float]
    p_failure: float
    detection: str
    diagnosis: str


#: How far a posterior's probabilities may sum from 1 (the wire's Estimate allows as much).
POSTERIOR_TOLERANCE = 1e-6


def check_plugin_estimate(est: PluginEstimate) -> PluginEstimate:
    """``est`` as a published estimate may carry it, copied; ValueError naming the field that may not.

    The engine's estimates are not validated again (see
    ``qbfd.common.schema.estimate_of``): what a plug-in returns is the one
    part of them nobody else checked, and a plug-in may be anybody's. Every
    probability a real number in [0, 1] (not NaN, not a bool or a string),
    the posterior summing to 1, its states and the diagnosis named,
    ``detection`` "ok" or "failure". A p_failure off [0, 1] by round-off
    (within :data:`POSTERIOR_TOLERANCE`) is clamped, as the estimate did
    before. What comes back is plain floats and strs (numpy's become them),
    in a posterior of its own: a plug-in that reuses its dict cannot change
    an estimate already built from it.
    """
    posterior: dict[str, float] = {}
    for state, p in est.posterior.items():
        if type(state) is not str:
            if not isinstance(state, str):
                raise ValueError(f"posterior: state {state!r} is not a name")
            state = str(state)
        if not state:
            raise ValueError("posterior: state '' is not a name")
        posterior[state] = _probability(state, p)
    if posterior:
        total = math.fsum(posterior.values())
        if abs(total - 1.0) > POSTERIOR_TOLERANCE:
            raise ValueError(f"posterior: probabilities sum to {total}, not 1 (tolerance {POSTERIOR_TOLERANCE})")
    p_failure = _probability(None, est.p_failure, slack=POSTERIOR_TOLERANCE)
    if est.detection not in ("ok", "failure"):
        raise ValueError(f"detection: {est.detection!r} is neither 'ok' nor 'failure'")
    if not isinstance(est.diagnosis, str) or not est.diagnosis:
        raise ValueError(f"diagnosis: {est.diagnosis!r} is not a name")
    return PluginEstimate(posterior, min(1.0, max(0.0, p_failure)), str(est.detection), str(est.diagnosis))


def _probability(state: str | None, value: Any, slack: float = 0.0) -> float:
    """``value`` as the posterior's probability of ``state`` (None: p_failure), a float; ValueError naming it."""
    if type(value) is float:  # the usual case, without the costlier checks below
        p = value
    elif isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{_field(state)}: {value!r} is not a number")
    else:
        try:
            p = float(value)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{_field(state)}: {value!r} is not a number") from None
    if not -slack <= p <= 1.0 + slack:  # False for NaN too
        raise ValueError(f"{_field(state)}: {value!r} is not a probability in [0, 1]")
    return p


def _field(state: str | None) -> str:
    return "p_failure" if state is None else f"posterior[{state!r}]"


class PluginSettings(BaseModel):
    """Base of every plug-in's settings: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class DiagnosisPlugin:
    """Base class of the diagnosis methods.

    Subclasses set ``name`` and ``Settings`` and implement :meth:`step`;
    ``snapshot``/``restore`` are optional (the default refuses, so a service
    never silently restores a plug-in to a wrong state).
    """

    name: ClassVar[str] = ""
    Settings: ClassVar[type[PluginSettings]] = PluginSettings

    def __init__(self, model: CompiledModel, settings: Mapping[str, Any] | None = None):
        self.model = model
        try:
            self.settings = self.Settings.model_validate(dict(settings or {}))
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']} (value: {e.get('input')!r})"
                for e in exc.errors()
            )
            raise ConfigError(f"plug-in {self.name!r}: invalid settings: {problems}") from None

    @property
    def states(self) -> tuple[str, ...]:
        return self.model.states

    def step(self, evidence: Mapping[str, float] | None, dt: float) -> PluginEstimate:
        """Advance by ``dt`` seconds and take ``evidence`` into account (None: no evidence)."""
        raise NotImplementedError

    @classmethod
    def steps_together(cls) -> bool:
        """Whether :meth:`step_many` steps several plug-ins of this class at once; the engine then hands it
        the burst's, else it steps each with :meth:`step`."""
        return False

    @classmethod
    def step_many(
        cls, plugins: "list[DiagnosisPlugin]", evidence: "list[Mapping[str, float] | None]", dts: list[float]
    ) -> "list[PluginEstimate]":
        """:meth:`step` of several plug-ins of this class, one evidence and ``dt`` each, in order.

        For a method that can vectorise over components (and says so in
        :meth:`steps_together`). All or none: when it raises, none of them
        may have stepped, since the engine then steps each on its own so
        that only a failing one is isolated.
        """
        raise NotImplementedError(f"plug-in {cls.name!r} steps one at a time")

    def slices(self, dt: float) -> float:
        """``dt`` seconds as a number of the model's time slices (never negative)."""
        return max(0.0, float(dt)) / self.model.slice_seconds

    def snapshot(self) -> dict[str, Any]:
        raise NotImplementedError(f"plug-in {self.name!r} cannot snapshot its state")

    def restore(self, snapshot: Mapping[str, Any]) -> None:
        raise NotImplementedError(f"plug-in {self.name!r} cannot restore a snapshot")


def estimate_from_posterior(states: tuple[str, ...], posterior: Mapping[str, float]) -> PluginEstimate:
    """MAP detection (eq. 10; a tie raises the alarm) and diagnosis of a posterior."""
    p_ok = float(posterior.get(states[0], 0.0))
    p_failure = min(1.0, max(0.0, 1.0 - p_ok))
    diagnosis = max(states, key=lambda s: posterior.get(s, 0.0))
    return PluginEstimate(
        posterior={s: float(posterior.get(s, 0.0)) for s in states},
        p_failure=p_failure,
        detection="failure" if p_failure >= 0.5 else "ok",
        diagnosis=diagnosis,
    )
