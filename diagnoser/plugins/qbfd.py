"""QBFD as in the paper: hard evidence, one level per observation.

Each raw value is grounded to the level (bin) that contains it and the DBN
is filtered exactly (:class:`diagnoser.dbn.QbfdFilter`).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from qbfd.common.compiled import CompiledModel
from qbfd.diagnoser.dbn import QbfdFilter, step_filters
from qbfd.diagnoser.plugins.base import DiagnosisPlugin, PluginEstimate, PluginSettings


class QbfdSettings(PluginSettings):
    """The paper-faithful filter has nothing to tune: the model says it all."""


class QbfdPlugin(DiagnosisPlugin):
    """Paper-faithful QBFD (section III): hard-binned evidence, exact forward filtering."""

    name = "qbfd"
    Settings = QbfdSettings

    def __init__(self, model: CompiledModel, settings: Mapping[str, Any] | None = None):
        super().__init__(model, settings)
        self.filter = QbfdFilter(model)

    def step(self, evidence: Mapping[str, float] | None, dt: float) -> PluginEstimate:
        d = self.filter.step(evidence, self.slices(dt))
        return PluginEstimate(d.posterior, d.p_failure, d.detection, d.diagnosis)

    @classmethod
    def steps_together(cls) -> bool:
        # not a subclass with evidence of its own (qbfd_soft): its step is not the filter's
        return cls.step is QbfdPlugin.step

    @classmethod
    def step_many(
        cls, plugins: list[DiagnosisPlugin], evidence: list[Mapping[str, float] | None], dts: list[float]
    ) -> list[PluginEstimate]:
        """The burst's filters stepped at once, all or none (:func:`diagnoser.dbn.step_filters`)."""
        if not cls.steps_together():
            return super().step_many(plugins, evidence, dts)
        filters = [p.filter for p in plugins]  # type: ignore[attr-defined]
        slices = [p.slices(dt) for p, dt in zip(plugins, dts)]
        return [PluginEstimate(d.posterior, d.p_failure, d.detection, d.diagnosis)
                for d in step_filters(filters, evidence, slices)]

    def snapshot(self) -> dict[str, Any]:
        return {"belief": self.filter.belief.tolist()}

    def restore(self, snapshot: Mapping[str, Any]) -> None:
        belief = np.asarray(snapshot["belief"], dtype=float)
        if belief.shape != (self.model.n_states,) or not np.isfinite(belief).all() or abs(belief.sum() - 1) > 1e-6:
            raise ValueError(f"snapshot belief does not fit model states {self.model.states}: {belief.tolist()}")
        self.filter.belief = belief / belief.sum()
