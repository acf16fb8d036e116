"""The diagnoser's state file: what it learned and believes, kept across restarts.

The service saves the engine's components every :data:`SAVE_EVERY` seconds
(less often when a save takes long: at most 5 % of the time) and when it stops, and restores them when it starts, so that a restart costs
no warm-up and a failing component stays failing. The file is
``<state dir>/diagnoser.state`` (:func:`default_state_dir`), written
atomically: a temporary file in the same directory, flushed to disk, renamed
over the old one, and the directory flushed, so a crash at any moment leaves
the old file or the new, never a torn one.

Format: one msgpack map, version 1::

    format      "qbfd-diagnoser-state"
    version     1
    written     wall time of the save (s since the epoch)
    components  one map per component:
      robot, component   names
      plugin, plugin_settings, model_source, model_digest
                         the rule it ran under: plug-in, its settings, model
                         file or built-in name, sha256 of the model's text
      last_seq, last_source_t, incarnation, intervals
                         the last sequence number, source time and agent
                         incarnation used (order checks), the agent's recent
                         sampling intervals (staleness)
      evidence_age, step_age, adapt_age
                         seconds before ``written`` of its last evidence (null:
                         none yet), last filter step and last adaptation
      warmup             while warming up: {elapsed (s, null: not started), samples}
      model              once running: the compiled model (the ``qbfd model
                         compile`` JSON object), so nothing is recompiled
      belief             the plug-in's snapshot (QBFD: {"belief": [P(state)...]})
      estimate           the last estimate of the plug-in: posterior, p_failure,
                         detection, diagnosis
      adapted            the baseline window that keeps adapting, as the last
                         adaptation compiled the model from it
      relearn            a baseline reset's warm-up in progress, as ``warmup``

``samples`` map each observation the model learns a baseline of to its
values, packed as little-endian float64 bytes. A component whose rule has
changed since (another model file or text, another plug-in) comes back with
its old model and belief, and learns a baseline for the new rule beside them
(a reset's warm-up). The time the diagnoser was down does not count as
warm-up, nor is it predicted over: the belief waits for evidence.

A file that cannot be read, is not this format, or fails validation names the
file and the field (:class:`StateError`); the service logs it, moves it aside
(``diagnoser.state.bad-<time>``) and starts fresh. A component that does not
fit any more (its stored model or belief refused) starts fresh alone.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from qbfd.common import keys
from qbfd.common.compiled import CompiledModel
from qbfd.common.errors import QbfdError
from qbfd.common.model import Baseline, LoadedModel, WarmUp
from qbfd.common.schema import Estimate
from qbfd.diagnoser.plugins import PluginEstimate, check_plugin_estimate, create

if TYPE_CHECKING:
    from qbfd.diagnoser.engine import Component, DiagnosisEngine

log = logging.getLogger("qbfd.diagnoser")

FORMAT = "qbfd-diagnoser-state"
VERSION = 1
FILE_NAME = "diagnoser.state"
#: Seconds between two saves while the diagnoser runs (and one more when it stops).
SAVE_EVERY = 5.0


class StateError(QbfdError, ValueError):
    """A state file that cannot be used: it names the file and the field."""


def default_state_dir() -> Path:
    """``$STATE_DIRECTORY`` (systemd's ``StateDirectory=``), else ``$XDG_STATE_HOME/qbfd``, else ``~/.local/state/qbfd``."""
    systemd = os.environ.get("STATE_DIRECTORY", "")
    if systemd:
        return Path(systemd.split(":")[0])
    xdg = os.environ.get("XDG_STATE_HOME", "")
    # the XDG base directory specification: a relative path is invalid and ignored
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".local" / "state"
    return base / "qbfd"


# ------------------------------------------------------------------ format
#: an age or interval: what the engine counts with must be a number (an infinite interval would make a
#: component never stale, an infinite age its evidence time -inf on the wire)
Age = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"not a finite number: {value!r}")
    return value


class WarmUpState(_Strict):
    elapsed: Age | None = None
    samples: dict[str, bytes] = Field(default_factory=dict)

    @field_validator("samples")
    @classmethod
    def _packed(cls, value: dict[str, bytes]) -> dict[str, bytes]:
        for name, packed in value.items():
            if len(packed) % 8:
                raise ValueError(f"{name}: {len(packed)} bytes, not a whole number of float64 values")
            if not np.isfinite(_unpack(packed)).all():
                raise ValueError(f"{name}: a value that is not finite")
        return value


class EstimateState(_Strict):
    posterior: dict[str, float]
    p_failure: float = Field(ge=0, le=1)
    detection: Literal["ok", "failure"]
    diagnosis: str


class ComponentState(_Strict):
    robot: str
    component: str
    plugin: str
    plugin_settings: dict[str, Any] = Field(default_factory=dict)
    model_source: str
    model_digest: str
    #: what an observation's seq can be: it goes on the wire as the estimate's obs_seq
    last_seq: int | None = Field(default=None, ge=0, le=2**64 - 1)
    last_source_t: float = Field(default=0.0, allow_inf_nan=False)
    incarnation: int | None = None
    intervals: list[Age] = Field(default_factory=list, max_length=20)
    evidence_age: Age | None = None
    step_age: Age = 0.0
    adapt_age: Age = 0.0
    warmup: WarmUpState | None = None
    model: dict[str, Any] | None = None
    belief: dict[str, Any] | None = None
    estimate: EstimateState | None = None
    adapted: WarmUpState | None = None
    relearn: WarmUpState | None = None

    @field_validator("robot", "component")
    @classmethod
    def _name(cls, value: str, info: Any) -> str:
        return keys.validate_name(value, info.field_name)

    @field_validator("last_source_t", "step_age", "adapt_age")
    @classmethod
    def _finite_time(cls, value: float) -> float:
        return _finite(value)


class StateFile(_Strict):
    format: Literal["qbfd-diagnoser-state"]
    version: Literal[1]
    written: float
    components: list[ComponentState]


def _pack(values: Any) -> bytes:
    return np.asarray(values, dtype="<f8").tobytes()


def _unpack(packed: bytes) -> np.ndarray:
    return np.frombuffer(packed, dtype="<f8")


# ----------------------------------------------------------------- reading
def load(path: Path) -> StateFile:
    """Read and validate a state file; :class:`StateError` names the file and the field."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise StateError(f"{path}: cannot read: {exc}") from None
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for foreign bytes
        raise StateError(f"{path}: not a qbfd state file (not msgpack: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise StateError(f"{path}: format: not a qbfd state file (format {found!r}, expected {FORMAT!r})")
    try:
        return StateFile.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(map(str, e["loc"])) or "top level"
        more = f" (and {len(exc.errors()) - 1} more problems)" if len(exc.errors()) > 1 else ""
        raise StateError(f"{path}: {where}: {e['msg']}{more}") from None


def move_aside(path: Path) -> Path:
    """Rename an unusable state file out of the way, keeping it for a look; returns where it went."""
    target = path.with_name(f"{path.name}.bad-{time.strftime('%Y%m%dT%H%M%S')}")
    os.replace(path, target)
    return target


# ----------------------------------------------------------------- writing
_write_lock = threading.Lock()


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically and durably (temporary file, fsync, rename, fsync of the directory)."""
    with _write_lock:  # the periodic save in its thread and the last one at shutdown
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = path.with_name(f".{path.name}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        dirfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dirfd)
        finally:
            os.close(dirfd)


_digests: dict[int, tuple[LoadedModel, str]] = {}


def model_digest(loaded: LoadedModel) -> str:
    """sha256 of the model's content, so that an edited file is told from the one a state was saved with."""
    known = _digests.get(id(loaded))
    if known is None or known[0] is not loaded:
        text = loaded.spec.model_dump_json() if loaded.spec is not None else loaded.compiled.to_json(None)  # type: ignore[union-attr]
        known = _digests[id(loaded)] = (loaded, hashlib.sha256(text.encode()).hexdigest())
    return known[1]


def _observations(loaded: LoadedModel) -> frozenset[str]:
    """What compiling reads of a baseline: the observations with relative bins or learned rows."""
    return frozenset(loaded.needs_baseline)


def _samples(baseline: Baseline, names: frozenset[str]) -> dict[str, list[float]]:
    # a copy taken on the loop, packed by the thread
    return {n: list(v) for n, v in baseline.samples.items() if n in names}


def _warmup(warm: WarmUp, names: frozenset[str], now: float) -> dict[str, Any]:
    return {"elapsed": None if warm.started is None else max(0.0, now - warm.started), "samples": _samples(warm.baseline, names)}


class CaptureCache:
    """What changes seldom, kept between captures: each model as a dict, each window packed.

    A component's compiled model changes at an adaptation (every
    ``adapt_every`` s) and its window is saved as that adaptation used it,
    so a capture costs their conversion only once per adaptation, not on
    every save.
    """

    def __init__(self) -> None:
        self.models: dict[tuple[str, str], tuple[CompiledModel, dict[str, Any]]] = {}
        self.windows: dict[tuple[str, str], tuple[float, dict[str, bytes]]] = {}

    def model(self, key: tuple[str, str], model: CompiledModel) -> dict[str, Any]:
        known = self.models.get(key)
        if known is None or known[0] is not model:
            known = self.models[key] = (model, model.to_dict())
        return known[1]

    def window(self, key: tuple[str, str], comp: Component, names: frozenset[str]) -> dict[str, bytes]:
        known = self.windows.get(key)
        if known is None or known[0] != comp.last_adapt:
            assert comp.adapted is not None
            known = self.windows[key] = (comp.last_adapt, {n: _pack(v) for n, v in _samples(comp.adapted, names).items()})
        return known[1]

    def keep_only(self, keys: set[tuple[str, str]]) -> None:
        for table in (self.models, self.windows):
            for key in [k for k in table if k not in keys]:
                del table[key]


def capture(engine: DiagnosisEngine, now: float, cache: CaptureCache | None = None) -> list[dict[str, Any]]:
    """Copies of what a state file keeps of every component (on the event loop; cheap with a ``cache``)."""
    cache = cache or CaptureCache()
    cache.keep_only(set(engine.components))
    out = []
    for comp in list(engine.components.values()):
        rule = comp.rule
        names = _observations(rule.model)
        entry: dict[str, Any] = {
            "robot": comp.robot,
            "component": comp.name,
            "plugin": rule.plugin,
            "plugin_settings": dict(rule.settings),
            "model_source": rule.model.source,
            "model_digest": model_digest(rule.model),
            "last_seq": comp.last_seq,
            "last_source_t": comp.last_source_t,
            "incarnation": comp.incarnation,
            "intervals": list(comp.intervals),
            "evidence_age": max(0.0, now - comp.last_evidence) if comp.last_evidence else None,
            "step_age": max(0.0, now - comp.last_step),
            "adapt_age": max(0.0, now - comp.last_adapt),
        }
        if comp.plugin is None:
            if comp.warm is not None:
                entry["warmup"] = _warmup(comp.warm, names, now)
        else:
            try:
                entry["belief"] = comp.plugin.snapshot()
            except NotImplementedError:  # nothing to restore it from: it warms up again after a restart
                entry["warmup"] = {"elapsed": None, "samples": {}}
                out.append(entry)
                continue
            key = (comp.robot, comp.name)
            entry["plugin"] = comp.plugin.name
            entry["model"] = cache.model(key, comp.plugin.model)
            est = comp.last_plugin_estimate
            if est is not None:
                entry["estimate"] = {
                    "posterior": dict(est.posterior),
                    "p_failure": est.p_failure,
                    "detection": est.detection,
                    "diagnosis": est.diagnosis,
                }
            if comp.adapted is not None:
                entry["adapted"] = {"samples": cache.window(key, comp, names)}
            if comp.relearn is not None:
                entry["relearn"] = _warmup(comp.relearn, names, now)
        out.append(entry)
    return out


def encode(components: list[dict[str, Any]], written: float) -> bytes:
    """The file's bytes from :func:`capture` (off the event loop: the packing is the costly part)."""
    for entry in components:
        for part in ("warmup", "relearn"):  # the adapted window comes packed already
            if entry.get(part):
                entry[part]["samples"] = {n: _pack(v) for n, v in entry[part]["samples"].items()}
    return msgpack.packb(
        {"format": FORMAT, "version": VERSION, "written": written, "components": components}, use_bin_type=True
    )


# --------------------------------------------------------------- restoring
def _baseline(state: WarmUpState, adapting_over: int | None = None) -> Baseline:
    """A warm-up's baseline (all it saw), or one that keeps adapting over about ``adapting_over`` samples."""
    samples = {name: _unpack(packed).tolist() for name, packed in state.samples.items()}
    return Baseline(samples) if adapting_over is None else Baseline.adapting(samples, adapting_over)


def _restore_warmup(engine: DiagnosisEngine, state: WarmUpState, now: float, comp: Component) -> WarmUp:
    warm = engine.new_warmup(comp.rule)
    warm.baseline = _baseline(state)
    warm.started = None if state.elapsed is None else now - state.elapsed
    return warm


def _install(engine: DiagnosisEngine, comp: Component, s: ComponentState, now: float) -> None:
    """The stored model, plug-in and belief as the component's running plug-in."""
    assert s.model is not None and s.belief is not None and comp.deriver is not None
    model = CompiledModel.from_dict(s.model, f"{s.robot}/{s.component}: model")
    # the settings of the rule now in force; the stored ones only for a plug-in the rule no longer names
    settings = comp.rule.settings if s.plugin == comp.rule.plugin else s.plugin_settings
    plugin = create(s.plugin, model, settings)
    plugin.restore(s.belief)
    comp.plugin = plugin
    comp.deriver.use_model(model)
    if s.estimate is not None:
        # checked as a plug-in's result is: the estimates built from it are not validated again
        comp.last_plugin_estimate = check_plugin_estimate(PluginEstimate(  # which copies the posterior
            s.estimate.posterior, s.estimate.p_failure, s.estimate.detection, s.estimate.diagnosis
        ))
    if s.adapted is not None and engine.settings.adapt_every > 0:
        comp.adapted = _baseline(s.adapted, engine.settings.adapt_window)
    same_rule = (
        s.plugin == comp.rule.plugin
        and s.model_source == comp.rule.model.source
        and s.model_digest == model_digest(comp.rule.model)
    )
    if s.relearn is not None:
        comp.relearn = _restore_warmup(engine, s.relearn, now, comp)
    elif not same_rule:
        # the configuration changed: the old model keeps diagnosing until the new one has its baseline
        comp.relearn = engine.new_warmup(comp.rule)
        log.info(
            "%s/%s: rule changed since the state was saved (%s %s, now %s %s): learning a baseline for the new one",
            s.robot, s.component, s.plugin, s.model_source, comp.rule.plugin, comp.rule.model.source,
        )


def restore(
    engine: DiagnosisEngine, state: StateFile, now: float, wall: float, cache: CaptureCache | None = None
) -> list[Estimate]:
    """Put the saved components back into a fresh engine; returns their estimates, to publish at once.

    Ages are counted back from ``now``, the time the diagnoser was down
    included, so staleness goes on where it was; that time is not predicted
    over (the engine bounds a step without evidence), and does not count as
    warm-up. A component that does not fit is logged and starts fresh.
    ``cache`` gets the models and windows as read, so that the first save
    after a start does not convert them all again.
    """
    down = max(0.0, wall - state.written)
    out = []
    for s in state.components:
        comp = engine._component(s.robot, s.component, now)
        if comp is None:
            break  # max_components: the rest would be refused as well
        try:
            if s.model is not None and s.belief is not None:
                _install(engine, comp, s, now)
            elif s.warmup is not None and comp.plugin is None:
                comp.warm = _restore_warmup(engine, s.warmup, now, comp)
        except Exception as exc:  # one component that does not fit any more starts fresh, the others go on
            log.warning("%s/%s: state not restored, it starts fresh: %s", s.robot, s.component, exc)
            with engine._totals_lock:
                engine.remove(s.robot, s.component)
            continue
        comp.last_seq = s.last_seq
        comp.last_source_t = s.last_source_t
        comp.incarnation = s.incarnation
        comp.intervals.extend(s.intervals)
        comp.longest_interval = max(comp.intervals, default=0.0)
        if s.evidence_age is not None:
            comp.last_evidence = now - (s.evidence_age + down)
        comp.last_step = now - (s.step_age + down)
        comp.last_adapt = now - (s.adapt_age + down)
        if cache is not None and comp.plugin is not None and s.model is not None:
            cache.models[(s.robot, s.component)] = (comp.plugin.model, s.model)
            if comp.adapted is not None and s.adapted is not None:
                cache.windows[(s.robot, s.component)] = (comp.last_adapt, dict(s.adapted.samples))
        out.append(engine._publish(comp, engine._restamp(comp, now)))
    return out
