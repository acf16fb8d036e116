"""Cause-effect model files: what a person writes to describe a component.

A model file (TOML) declares, for one kind of component, its observations and
how each is discretised, its root causes, and for each root cause its
qualitative effect on each observation, plus the transition parameters of
eq. (14) of the paper. :func:`compile_model` turns it into the numbers of a
:class:`~common.compiled.CompiledModel`. ``docs/models.md`` explains the
format with an example; the built-in generic model is
``common/models/generic.toml``.

Validation happens at load: every problem found is reported at once in a
:class:`~common.errors.ModelError` naming the file, the field and the value.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Collection, Literal, Mapping, Sequence, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from qbfd.common.compiled import ROW_SUM_TOLERANCE, CompiledModel, CompiledObservation
from qbfd.common.errors import ModelError
from qbfd.common.ring import FloatRing

NAME_PATTERN = r"^[A-Za-z_][A-Za-z0-9_.-]*$"

#: Qualitative effects with a meaning of their own; any other string is a level name.
UNCHANGED = "unchanged"  # same distribution as in failure-free operation
ANY = "any"  # no information: uniform over all levels
INCREASED = "increased"  # one of the levels above the failure-free ones
DECREASED = "decreased"  # one of the levels below the failure-free ones
LEARNED = "learned"  # (failure-free state only) the histogram seen during warm-up
KEYWORDS = (UNCHANGED, ANY, INCREASED, DECREASED, LEARNED)

Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=64)]
Probability = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Effect = Union[Name, list[Name]]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ModelHeader(_Strict):
    """The ``[model]`` table."""

    name: Name
    description: str = ""
    #: Length of one time slice of the DBN, seconds. Converts MTBF/MTTR.
    slice: Positive = 1.0
    #: Name of the failure-free state (``states[0]`` of the compiled model).
    ok_state: Name = "ok"
    #: Belief before the first step: P(ok); the rest is shared equally by the root causes.
    prior_ok: Probability = 0.97
    #: Or an explicit belief per state (overrides ``prior_ok``); must sum to 1.
    prior: dict[Name, Probability] | None = None


class ObservationSpec(_Strict):
    """One ``[observations.NAME]`` table: how a raw value becomes a level."""

    description: str = ""
    unit: str = ""
    #: Names of the K levels (bins), lowest first.
    levels: list[Name] = Field(min_length=2)
    #: K-1 strictly increasing edges: absolute values, or factors of the
    #: baseline when ``relative`` is true.
    edges: list[Finite] = Field(min_length=1)
    relative: bool = False
    #: Relative edges are clipped to [min_edges, max_edges] (absolute values),
    #: so a baseline near zero or near saturation still gives usable levels.
    min_edges: list[Finite] | None = None
    max_edges: list[Finite] | None = None
    #: The learned baseline is raised to at least this value.
    baseline_min: Positive = 1e-3
    #: Probability mass a qualitative effect leaves to the other levels
    #: (measurement noise, lag of rates at transitions). Never 0, so that no
    #: single reading can be impossible under every state.
    noise: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.05
    #: Share of a learned failure-free row moved to the levels above the
    #: highest one the warm-up saw (in at least 5 % of its samples): a healthy component gets busier than its
    #: warm-up (a burst, a large job), so one reading up there must be no
    #: proof of a failure. It is taken from the levels the warm-up saw, in
    #: proportion (at most half of their share). A component that idled
    #: through its warm-up then reads its quiet level as a little less
    #: likely than a deadlock does; the model must keep other evidence that
    #: idling matches better (the generic model's thread states), or idling
    #: would drift into a deadlock.
    learned_above: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    #: Likewise, the share moved to the levels below the lowest one the
    #: warm-up saw, except the lowest level of all: a healthy component gets
    #: slower than its warm-up (a busy host, a quiet hour), while its
    #: silence (the lowest level, a deadlock's) stays as unlikely as before.
    learned_below: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0

    @model_validator(mode="after")
    def _shapes(self) -> "ObservationSpec":
        k = len(self.levels)
        if len(set(self.levels)) != k:
            raise ValueError(f"levels: duplicate names in {self.levels}")
        clash = [lv for lv in self.levels if lv in KEYWORDS]
        if clash:
            raise ValueError(f"levels: {clash} are reserved effect keywords")
        if len(self.edges) != k - 1:
            raise ValueError(f"edges: {k} levels need {k - 1} edges, got {len(self.edges)}: {self.edges}")
        if any(b <= a for a, b in zip(self.edges, self.edges[1:])):
            raise ValueError(f"edges: not strictly increasing: {self.edges}")
        for label, bound in (("min_edges", self.min_edges), ("max_edges", self.max_edges)):
            if bound is None:
                continue
            if not self.relative:
                raise ValueError(f"{label}: only meaningful with relative = true")
            if len(bound) != k - 1:
                raise ValueError(f"{label}: expected {k - 1} values, got {len(bound)}: {bound}")
            if any(b <= a for a, b in zip(bound, bound[1:])):
                raise ValueError(f"{label}: not strictly increasing: {bound}")
        if self.relative and any(e <= 0 for e in self.edges):
            raise ValueError(f"edges: relative edges are factors of the baseline and must be > 0: {self.edges}")
        if self.min_edges and self.max_edges:
            bad = [(lo, hi) for lo, hi in zip(self.min_edges, self.max_edges) if lo > hi]
            if bad:
                raise ValueError(f"min_edges/max_edges: minimum above maximum in {bad}")
        return self


class RootCauseSpec(_Strict):
    """One ``[root_causes.NAME]`` table."""

    description: str = ""
    #: Failure occurrence per slice e_m (eq. 14), or the mean time between
    #: failures of this cause in seconds.
    occurrence: Probability | None = None
    mtbf: Positive | None = None
    #: Recovery per slice r_m, its complement staying theta_m = 1 - r_m, or
    #: the mean time to recovery in seconds.
    recovery: Probability | None = None
    staying: Probability | None = None
    mttr: Positive | None = None
    #: Qualitative effect on each observation (a level, a list of levels, or
    #: one of the keywords). An observation left out is ``unchanged``.
    effects: dict[Name, Effect] = Field(default_factory=dict)
    #: Explicit rows P(level | this cause) that override ``effects``.
    cpt: dict[Name, list[Probability]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _one_of_each(self) -> "RootCauseSpec":
        for names in (("occurrence", "mtbf"), ("recovery", "staying", "mttr")):
            given = [f"{n} = {getattr(self, n)}" for n in names if getattr(self, n) is not None]
            if len(given) != 1:
                raise ValueError(f"give exactly one of {', '.join(names)} (got {', '.join(given) or 'none'})")
        return self


class DemandSpec(_Strict):
    """The ``[demand]`` table: what a demand-driven component says by being silent (see common/evidence.py)."""

    #: Quiet levels: while a demand-driven component has no demand, a reading
    #: at one of these levels is left out of the evidence (``msg_rate =
    #: ["zero", "low"]``: no requests, no replies, is no evidence of a
    #: failure); readings at the other levels (messages flowing, a core busy)
    #: still count.
    quiet: dict[Name, list[Name]] = Field(default_factory=dict)


class ModelSpec(_Strict):
    """A whole cause-effect model file."""

    model: ModelHeader
    observations: dict[Name, ObservationSpec] = Field(min_length=1)
    #: Levels of each observation in failure-free operation; an observation
    #: left out uses its level named ``normal``.
    normal: dict[Name, Effect] = Field(default_factory=dict)
    root_causes: dict[Name, RootCauseSpec] = Field(min_length=1)
    demand: DemandSpec = Field(default_factory=DemandSpec)

    @field_validator("observations", "root_causes", mode="before")
    @classmethod
    def _tables(cls, value: Any) -> Any:
        if isinstance(value, dict) and not value:
            raise ValueError("at least one entry is required")
        return value

    # -------------------------------------------------------------- helpers
    @property
    def states(self) -> tuple[str, ...]:
        return (self.model.ok_state, *self.root_causes)

    @property
    def needs_baseline(self) -> tuple[str, ...]:
        """Observations whose bins are relative to a learned baseline."""
        learned = {n for n, e in self.normal.items() if e == LEARNED}
        return tuple(n for n, o in self.observations.items() if o.relative or n in learned)

    def transition_parameters(self) -> dict[str, tuple[float, float]]:
        """(e_m, r_m) per root cause for one slice; see :func:`per_slice`."""
        dt = self.model.slice
        out = {}
        for name, rc in self.root_causes.items():
            e = rc.occurrence if rc.occurrence is not None else per_slice(rc.mtbf, dt)
            if rc.recovery is not None:
                r = rc.recovery
            elif rc.staying is not None:
                r = 1.0 - rc.staying
            else:
                r = per_slice(rc.mttr, dt)
            out[name] = (float(e), float(r))
        return out


def per_slice(mean_time: float, slice_seconds: float) -> float:
    """Probability that an exponential event of mean ``mean_time`` s happens within one slice.

    ``1 - exp(-slice/mean)``: exact for a memoryless process observed once a
    slice, and close to ``slice/mean`` when the mean is long.
    """
    return 1.0 - math.exp(-slice_seconds / mean_time)


# ----------------------------------------------------------------- loading
def _format_validation(exc: ValidationError) -> list[str]:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "top level"
        msg = err["msg"].removeprefix("Value error, ")
        value = err.get("input")
        if isinstance(value, dict):
            # a check over a whole table: its message names the fields, and the
            # table itself would only bury them
            lines.append(f"{loc}: {msg}")
            continue
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        lines.append(f"{loc}: {msg} (value: {shown})")
    return lines


def _semantic_problems(spec: ModelSpec) -> list[str]:
    """Cross-references pydantic cannot check field by field."""
    problems = []
    obs = spec.observations
    if spec.model.ok_state in spec.root_causes:
        problems.append(f"root_causes.{spec.model.ok_state}: the failure-free state cannot also be a root cause")

    def check_effect(where: str, oname: str, effect: Effect, in_normal: bool) -> None:
        if oname not in obs:
            problems.append(f"{where}.{oname}: unknown observation {oname!r} (known: {sorted(obs)})")
            return
        levels = obs[oname].levels
        items = [effect] if isinstance(effect, str) else effect
        if not items:
            problems.append(f"{where}.{oname}: empty list of levels")
        for item in items:
            if item in KEYWORDS:
                if len(items) > 1 or not isinstance(effect, str):
                    problems.append(f"{where}.{oname}: keyword {item!r} must stand alone, not in a list: {effect!r}")
                elif item == LEARNED and not in_normal:
                    problems.append(f"{where}.{oname}: 'learned' is only allowed in [normal]")
                elif in_normal and item != LEARNED:
                    problems.append(
                        f"{where}.{oname}: {item!r} describes a change from normal operation and cannot be "
                        "used in [normal] (give levels or 'learned')"
                    )
            elif item not in levels:
                problems.append(f"{where}.{oname}: unknown level {item!r} (levels: {levels})")

    for oname, effect in spec.normal.items():
        check_effect("normal", oname, effect, in_normal=True)
    for oname, o in obs.items():
        if oname not in spec.normal and "normal" not in o.levels:
            problems.append(
                f"normal.{oname}: no failure-free level given and observation has no level named 'normal'"
            )
    for rname, rc in spec.root_causes.items():
        for oname, effect in rc.effects.items():
            check_effect(f"root_causes.{rname}.effects", oname, effect, in_normal=False)
            # 'increased'/'decreased' need a level beyond the normal ones; knowable now
            # unless the normal levels are learned during warm-up
            normal = spec.normal.get(oname, "normal")
            if effect in (INCREASED, DECREASED) and oname in obs and normal != LEARNED:
                lv = obs[oname].levels
                normal_levels = [normal] if isinstance(normal, str) else normal
                idx = [lv.index(x) for x in normal_levels if x in lv]
                if idx and ((effect == INCREASED and max(idx) == len(lv) - 1) or (effect == DECREASED and min(idx) == 0)):
                    problems.append(
                        f"root_causes.{rname}.effects.{oname}: {effect!r} but no level lies "
                        f"{'above' if effect == INCREASED else 'below'} the normal levels {normal_levels} of {lv}"
                    )
        for oname, row in rc.cpt.items():
            where = f"root_causes.{rname}.cpt.{oname}"
            if oname not in obs:
                problems.append(f"{where}: unknown observation {oname!r}")
                continue
            if len(row) != len(obs[oname].levels):
                problems.append(
                    f"{where}: expected {len(obs[oname].levels)} probabilities (levels {obs[oname].levels}), "
                    f"got {len(row)}: {row}"
                )
            elif abs(sum(row) - 1.0) > ROW_SUM_TOLERANCE:
                problems.append(f"{where}: sums to {sum(row):.9g}, not 1")
    for oname, quiet in spec.demand.quiet.items():
        if oname not in obs:
            problems.append(f"demand.quiet.{oname}: unknown observation {oname!r} (known: {sorted(obs)})")
            continue
        for level in quiet:
            if level not in obs[oname].levels:
                problems.append(f"demand.quiet.{oname}: unknown level {level!r} (levels: {obs[oname].levels})")
    params = spec.transition_parameters()
    total = sum(e for e, _ in params.values())
    if total >= 1.0:
        problems.append(f"root_causes: occurrence probabilities per slice sum to {total:.6g}, must be < 1")
    if spec.model.prior is not None:
        prior = spec.model.prior
        unknown = set(prior) - set(spec.states)
        if unknown:
            problems.append(f"model.prior: unknown states {sorted(unknown)} (states: {list(spec.states)})")
        if abs(sum(prior.values()) - 1.0) > ROW_SUM_TOLERANCE:
            problems.append(f"model.prior: sums to {sum(prior.values()):.9g}, not 1")
    return problems


def parse_model(data: Mapping[str, Any], source: str = "<string>") -> ModelSpec:
    """Validate a parsed model file; raise :class:`ModelError` listing every problem."""
    try:
        spec = ModelSpec.model_validate(data)
    except ValidationError as exc:
        raise ModelError(source, _format_validation(exc)) from None
    problems = _semantic_problems(spec)
    if problems:
        raise ModelError(source, problems)
    return spec


def load_model(path: str | Path) -> ModelSpec:
    """Read and validate a TOML model file."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(str(path), [f"cannot read: {exc}"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(str(path), [f"not valid TOML: {exc}"]) from None
    return parse_model(data, str(path))


def builtin_model_path(name: str = "generic") -> Path:
    """Path of a model shipped with qbfd (``common/models/NAME.toml``)."""
    folder = Path(str(resources.files("qbfd.common") / "models"))
    path = folder / f"{name}.toml"
    if not path.exists():
        builtin = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
        raise ModelError(name, [f"no built-in model named {name!r} (built-in: {builtin}; or a .toml or .json file)"])
    return path


def load_builtin(name: str = "generic") -> ModelSpec:
    return load_model(builtin_model_path(name))


# ---------------------------------------------------------------- baseline
#: An adapting baseline keeps at most this many values of each observation:
#: every ``stride``-th sample of the ``adapt_window`` it spans. Its median
#: and bin shares from 225 values (every 8th of 1,800) are as good as from
#: all of them for a baseline learned from a few tens; 4 bytes a value kept,
#: for every component of a fleet, and a full window of 1,800 took half an
#: hour to fill, so a diagnoser's memory kept growing for that long.
WINDOW_KEPT = 256


@dataclass
class Baseline:
    """What was seen of each observation during a warm-up of normal operation.

    The baseline of an observation is the median of its warm-up values
    (robust to the odd spike); the values themselves give the learned
    failure-free CPT row.
    """

    samples: dict[str, Any] = field(default_factory=dict)
    #: Keep only the latest this many samples of each observation (None: all),
    #: for a baseline that keeps adapting after the warm-up.
    max_samples: int | None = None
    #: Keep every ``stride``-th sample only (see :data:`WINDOW_KEPT`).
    stride: int = 1
    #: Samples offered to :meth:`add`, kept or not.
    offered: int = 0

    def add(self, evidence: Mapping[str, float]) -> None:
        """Record one sample of each observation; a non-finite value is refused."""
        checked = {}
        for name, value in evidence.items():
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"baseline: {name}: non-finite value {value!r}")
            checked[name] = value
        self.offered += 1
        if (self.offered - 1) % self.stride:
            return
        for name, value in checked.items():
            values = self.samples.get(name)
            if values is None:
                values = self.samples[name] = [] if self.max_samples is None else FloatRing(maxlen=self.max_samples)
            values.append(value)

    @classmethod
    def adapting(cls, samples: Mapping[str, Any], span: int) -> "Baseline":
        """A baseline over about the latest ``span`` samples that keeps adapting, starting from ``samples``.

        Every ``stride``-th sample is kept, at most :data:`WINDOW_KEPT` values
        of each observation; the ones it starts from are kept whole. Its
        memory is taken at once (a window that adapts fills).
        """
        stride = -(-span // WINDOW_KEPT)
        kept = -(-span // stride)
        return cls({n: FloatRing(v, maxlen=kept, full=True) for n, v in samples.items()}, kept, stride)

    def window(self, span: int) -> "Baseline":
        """A copy that keeps adapting over about the latest ``span`` samples (see :meth:`adapting`)."""
        return Baseline.adapting(self.samples, span)

    def value(self, name: str) -> float | None:
        values = self.samples.get(name)
        return float(np.median(values)) if values else None

    def count(self, name: str) -> int:
        return len(self.samples.get(name, ()))

    def summary(self) -> dict[str, float]:
        return {n: v for n in self.samples if (v := self.value(n)) is not None}


class WarmUp:
    """Learning a baseline from normal operation, the same way in replay and in the live diagnoser.

    The warm-up starts with the first sample of a running process (samples of
    a dead one say nothing about normal operation and are left out), lasts
    ``seconds``, and ends only once ``min_samples`` samples were seen.
    """

    def __init__(self, seconds: float, min_samples: int = 5, keep: Collection[str] | None = None):
        self.seconds = seconds
        self.min_samples = min_samples
        self.baseline = Baseline()
        self.started: float | None = None
        #: the observations recorded (None: all): what compiling the model reads of a baseline, so that
        #: a component does not keep values of the twenty metrics its model never learns from
        self.keep = None if keep is None else frozenset(keep)
        self._taken = 0  # samples added, whatever they carried

    def add(self, evidence: Mapping[str, float], alive: bool, t: float) -> None:
        if not alive:
            return
        if self.started is None:
            self.started = t
        keep = self.keep
        self.baseline.add({k: v for k, v in evidence.items() if k != "alive" and (keep is None or k in keep)})
        self._taken += 1

    @property
    def samples(self) -> int:
        return max(self._taken, max((self.baseline.count(n) for n in self.baseline.samples), default=0))

    def done(self, t: float) -> bool:
        return self.started is not None and t - self.started >= self.seconds and self.samples >= self.min_samples

    def left(self, t: float) -> float:
        return self.seconds if self.started is None else max(0.0, self.seconds - (t - self.started))


@dataclass(frozen=True)
class CompileResult:
    """A compiled model and the observations left out of it, with reasons."""

    model: CompiledModel
    dropped: dict[str, str]


# --------------------------------------------------------------- compiling
def _levels_of(effect: Effect) -> list[str]:
    return [effect] if isinstance(effect, str) else list(effect)


def _row_for_levels(levels: Sequence[str], chosen: Sequence[str], noise: float) -> np.ndarray:
    """(1 - noise) shared by the chosen levels, ``noise`` by the others."""
    k = len(levels)
    mask = np.array([lv in chosen for lv in levels])
    n_in = int(mask.sum())
    if n_in == k:
        return np.full(k, 1.0 / k)
    row = np.where(mask, (1.0 - noise) / n_in, noise / (k - n_in))
    return row


def _edges(name: str, o: ObservationSpec, baseline: Baseline | None) -> tuple[np.ndarray | None, str]:
    if not o.relative:
        return np.asarray(o.edges, dtype=float), ""
    b = baseline.value(name) if baseline is not None else None
    if b is None:
        return None, "relative bins but no baseline value seen during warm-up"
    if not math.isfinite(b):
        return None, f"baseline value {b!r} is not finite"
    b = max(b, o.baseline_min)
    edges = np.asarray(o.edges, dtype=float) * b
    if o.min_edges is not None:
        edges = np.maximum(edges, o.min_edges)
    if o.max_edges is not None:
        edges = np.minimum(edges, o.max_edges)
    # strictly increasing by construction: factors > 0 and b > 0 scale an
    # increasing list, and clipping to increasing bounds keeps it increasing
    return edges, ""


#: Share of the warm-up samples a level needs to count as seen, for ``learned_above``.
LEARNED_SEEN = 0.05


def _learned_row(name: str, o: ObservationSpec, edges: np.ndarray, baseline: Baseline | None) -> np.ndarray | None:
    values = baseline.samples.get(name) if baseline is not None else None
    if not values:
        return None
    values = list(values)
    k = len(o.levels)
    counts = np.bincount(np.searchsorted(edges, np.asarray(values), side="right"), minlength=k).astype(float)
    # The noise share is the only smoothing, exactly as in a qualitative row:
    # an idle component whose warm-up was all 'zero' then gets (1 - ε) + ε/K
    # on 'zero', more than a deadlock's (1 - ε), so idling never drifts into
    # deadlock; extra (e.g. add-one) smoothing would tip that balance.
    row = (1.0 - o.noise) * counts / counts.sum() + o.noise / k
    # the highest level the warm-up really dwelt in: a stray sample or two
    # (a start-up burst) does not show what the component does when busy
    highest = int(np.flatnonzero(counts >= LEARNED_SEEN * counts.sum())[-1])
    if o.learned_above > 0 and highest < k - 1:
        donors = slice(0, highest + 1)
        moved = min(o.learned_above, row[donors].sum() / 2)
        row[donors] *= 1.0 - moved / row[donors].sum()
        row[highest + 1 :] += moved / (k - 1 - highest)
    # the lowest level dwelt in; the levels between it and the lowest level
    # of all (silence, a deadlock's) get learned_below, silence itself never
    lowest = int(np.flatnonzero(counts >= LEARNED_SEEN * counts.sum())[0])
    if o.learned_below > 0 and lowest >= 2:
        donors = slice(lowest, k)
        moved = min(o.learned_below, row[donors].sum() / 2)
        row[donors] *= 1.0 - moved / row[donors].sum()
        row[1:lowest] += moved / (lowest - 1)
    return row


def compile_model(spec: ModelSpec, baseline: Baseline | None = None, source: str = "<model>") -> CompileResult:
    """Turn a cause-effect model into the numbers of the DBN.

    Observations that need a baseline which ``baseline`` does not provide are
    left out (listed in ``dropped``) rather than guessed: no evidence is
    better than invented evidence.
    """
    states = spec.states
    n = len(states)
    params = spec.transition_parameters()

    # eq. (14): ok -> f_m with e_m, f_m -> f_m with theta_m, f_m -> ok with r_m,
    # and no direct transition between two failures (single fault).
    trans = np.zeros((n, n))
    for j, (e, r) in enumerate(params.values(), start=1):
        trans[0, j] = e
        trans[j, 0] = r
        trans[j, j] = 1.0 - r
    trans[0, 0] = 1.0 - trans[0, 1:].sum()

    if spec.model.prior is not None:
        prior = np.array([spec.model.prior.get(s, 0.0) for s in states])
    else:
        rest = (1.0 - spec.model.prior_ok) / (n - 1)
        prior = np.array([spec.model.prior_ok] + [rest] * (n - 1))

    observations = []
    dropped: dict[str, str] = {}
    for oname, o in spec.observations.items():
        edges, why = _edges(oname, o, baseline)
        if edges is None:
            dropped[oname] = why
            continue
        normal_effect = spec.normal.get(oname, "normal")
        if normal_effect == LEARNED:
            ok_row = _learned_row(oname, o, edges, baseline)
            if ok_row is None:
                dropped[oname] = "failure-free levels are learned but no value was seen during warm-up"
                continue
            normal_levels = [o.levels[int(np.argmax(ok_row))]]
        else:
            normal_levels = _levels_of(normal_effect)
            ok_row = _row_for_levels(o.levels, normal_levels, o.noise)
        idx = [o.levels.index(lv) for lv in normal_levels]
        lo, hi = min(idx), max(idx)
        rows = [ok_row]
        for rname, rc in spec.root_causes.items():
            if oname in rc.cpt:
                rows.append(np.asarray(rc.cpt[oname], dtype=float))
                continue
            effect = rc.effects.get(oname, UNCHANGED)
            if effect == UNCHANGED:
                rows.append(ok_row.copy())
            elif effect == ANY:
                rows.append(np.full(len(o.levels), 1.0 / len(o.levels)))
            elif effect in (INCREASED, DECREASED):
                chosen = o.levels[hi + 1 :] if effect == INCREASED else o.levels[:lo]
                if not chosen:
                    raise ModelError(
                        source,
                        [
                            f"root_causes.{rname}.effects.{oname}: {effect!r} but the learned normal level "
                            f"{normal_levels} has no level beyond it in {o.levels}"
                        ],
                    )
                rows.append(_row_for_levels(o.levels, chosen, o.noise))
            else:
                rows.append(_row_for_levels(o.levels, _levels_of(effect), o.noise))
        cpt = np.vstack(rows)
        cpt /= cpt.sum(axis=1, keepdims=True)
        observations.append(CompiledObservation(oname, edges, cpt, tuple(o.levels)))

    model = CompiledModel(
        states=states,
        prior=prior,
        transition=trans,
        observations=tuple(observations),
        name=spec.model.name,
        slice_seconds=spec.model.slice,
        demand_quiet={
            name: tuple(spec.observations[name].levels.index(lv) for lv in quiet)
            for name, quiet in spec.demand.quiet.items()
            if name not in dropped
        },
    )
    return CompileResult(model, dropped)


# ----------------------------------------------------------- any model file
@dataclass(frozen=True)
class LoadedModel:
    """A model file or compiled JSON, ready to compile once a baseline is known."""

    source: str
    spec: ModelSpec | None = None
    compiled: CompiledModel | None = None

    @property
    def needs_baseline(self) -> tuple[str, ...]:
        return self.spec.needs_baseline if self.spec is not None else ()

    @property
    def states(self) -> tuple[str, ...]:
        if self.spec is not None:
            return self.spec.states
        assert self.compiled is not None
        return self.compiled.states

    def compile(self, baseline: Baseline | None = None) -> CompileResult:
        if self.compiled is not None:
            return CompileResult(self.compiled, {})
        assert self.spec is not None
        return compile_model(self.spec, baseline, self.source)


def load_any(path_or_name: str | Path) -> LoadedModel:
    """A ``.json`` compiled model, a ``.toml`` model file, or a built-in name (``generic``)."""
    text = str(path_or_name)
    path = Path(text)
    if not path.exists() and "/" not in text and not path.suffix:
        path = builtin_model_path(text)
    if path.suffix == ".json":
        return LoadedModel(str(path), compiled=CompiledModel.from_json_file(path))
    return LoadedModel(str(path), spec=load_model(path))

