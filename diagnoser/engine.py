"""The diagnoser's core: one plug-in per component, timing, staleness, recombination.

Pure: it takes decoded observations and the current time and returns
estimates, robot and fleet states and hints; it never touches zenoh, so it
is tested with plain data and a fake clock. :mod:`qbfd.diagnoser.service` wraps it
with the network.

Per component the life is: *warm-up* (the baseline of normal operation is
learned from alive samples for ``warmup`` seconds and at least
``warmup_min_samples`` samples; estimates are WARN "warming up"), then
*running* (the plug-in is stepped on every observation, with the time
elapsed since its previous step, and at least once per slice without
evidence). No fresh evidence for ``stale_after`` seconds (by default three
times the longest sampling interval the component's agent used lately), or
the robot's agent gone, makes it STALE; a plug-in that raises, returns
something invalid, or a model that does not compile makes it ERROR. Nothing
reads as OK that is not known to be OK.

Time: ``now`` is a monotonic clock, so elapsed time and staleness survive
steps of the wall clock; the ``t`` stamps of what is published are wall
time, ``now + wall_offset``, with the offset kept current by the service.
"""

from __future__ import annotations

import logging
import threading
import zlib
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

from qbfd.common.evidence import EvidenceDeriver
from qbfd.common.logs import worth_logging
from qbfd.common.model import Baseline, WarmUp
from qbfd.common.schema import MAX_MESSAGE_BYTES, Estimate, FleetState, Hint, Observation, RobotState, estimate_of
from qbfd.diagnoser.config import LoadedConfig, ResolvedRule
from qbfd.diagnoser.plugins import DiagnosisPlugin, PluginEstimate, check_plugin_estimate, create
from qbfd.diagnoser.recombination import LEVEL_RANK, ChildState, Gate, any_of, evaluate, expected_failed, worst

log = logging.getLogger("qbfd.diagnoser")


@dataclass
class ComponentCounters:
    observations: int = 0
    applied: int = 0  # observations whose evidence went into a plug-in step (not warm-up, not out of order)
    agent_restarts: int = 0
    seq_gaps: int = 0  # observations lost between agent and diagnoser (seq jumps)
    out_of_order: int = 0
    seq_jumps: int = 0  # refused: seq further ahead of the last one than max_seq_jump
    resyncs: int = 0  # a stream refused for a while taken up again (see DiagnosisEngine._in_sequence)
    plugin_errors: int = 0

    def add(self, other: "ComponentCounters") -> None:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))


#: A refused stream is taken up again after this many observations in a row, over at least this long.
RESYNC_SAMPLES = 3
RESYNC_SECONDS = 1.0
#: Forgotten components named one by one in the log, per call of forget().
_FORGET_LOGGED = 10

#: What the fixed fields of a robot or fleet state take at most, message
#: included (:func:`_abridged`); the rest of a message is for its listing.
_FIXED_BYTES = 2048
_MESSAGE_CHARS = 600


def _str_bytes(text: str) -> int:
    """msgpack size of an ASCII string (names are ASCII)."""
    n = len(text)
    return n + (1 if n < 32 else 2 if n < 256 else 3)


def _fit(levels: dict[str, str], p_failure: dict[str, float], twice: set[str]) -> tuple[list[str], int]:
    """Which of ``levels`` one message lists, worst first, and how many it leaves out.

    Every entry costs its name and level, the names in ``twice`` their name
    once more (a robot state lists the failed and stale again).
    """
    cost = {n: _str_bytes(n) + 6 + (_str_bytes(n) if n in twice else 0) for n in levels}
    budget = MAX_MESSAGE_BYTES - _FIXED_BYTES
    if sum(cost.values()) <= budget:
        return list(levels), 0
    order = sorted(levels, key=lambda n: (-LEVEL_RANK[levels[n]], -p_failure.get(n, 0.0), n))
    listed: list[str] = []
    for name in order:
        budget -= cost[name]
        if budget < 0:
            break
        listed.append(name)
    return listed, len(levels) - len(listed)


def _abridged(what: str, names: Iterable[str]) -> str:
    """``what: a, b, c`` cut to a bounded length, saying how many names were left out."""
    names = list(names)
    text = f"{what}: {', '.join(names)}"
    if len(text) <= _MESSAGE_CHARS:
        return text
    shown: list[str] = []
    used = len(what) + 2
    for name in names:
        used += len(name) + 2
        if used > _MESSAGE_CHARS - 20:
            break
        shown.append(name)
    return f"{what}: {', '.join(shown)} and {len(names) - len(shown)} more"


@dataclass
class _Stream:
    """Observations of one component refused in a row, consistent among themselves."""

    incarnation: int | None
    seq: int
    t: float
    count: int
    since: float  # when the first of them arrived (diagnoser clock)

    def continued_by(self, obs: Observation, max_jump: int) -> bool:
        return obs.incarnation == self.incarnation and self.seq < obs.seq <= self.seq + max_jump and obs.t >= self.t


@dataclass
class Component:
    """Everything the engine keeps about one (robot, component)."""

    robot: str
    name: str
    rule: ResolvedRule
    warm: WarmUp | None = None  # set when the component is created
    plugin: DiagnosisPlugin | None = None
    last_step: float = 0.0
    last_evidence: float = 0.0
    last_seq: int | None = None
    last_source_t: float = 0.0
    incarnation: int | None = None  # of the agent process whose observations are used
    pending: "_Stream | None" = None  # the stream of observations refused since the last one used
    estimate: Estimate | None = None
    last_plugin_estimate: PluginEstimate | None = None
    error: str = ""
    counters: ComponentCounters = field(default_factory=ComponentCounters)
    last_hint: float = -1e18
    not_running_since: float | None = None  # warm-up only: when the process was last seen gone
    last_publish: float = -1e18  # when ``published`` was (diagnoser clock)
    #: the estimate last published; ``estimate`` is the latest, published or not (see DiagnosisEngine.due)
    published: Estimate | None = None
    intervals: deque = field(default_factory=lambda: deque(maxlen=20))
    #: the longest of ``intervals``, kept with them: staleness reads it several times a step
    longest_interval: float = 0.0
    deriver: EvidenceDeriver | None = None  # derived observations and demand gating (common/evidence.py)
    adapted: Baseline | None = None  # the baseline that keeps adapting after the warm-up
    last_adapt: float = 0.0
    #: a new warm-up beside the running plug-in (a baseline reset, or a model the
    #: configuration changed): learns only while that plug-in reads no failure
    relearn: WarmUp | None = None
    #: its agent came back after it had gone: stale until an observation of the new agent
    awaiting_evidence: bool = False


class _Due:
    """An observation taken in up to its component's plug-in step (see DiagnosisEngine.observe_many)."""

    __slots__ = ("comp", "used", "evidence", "alive", "seq")

    def __init__(self, comp: Component, used: dict[str, float], evidence: dict[str, float], alive: bool,
                 seq: int) -> None:
        self.comp, self.used, self.evidence, self.alive, self.seq = comp, used, evidence, alive, seq


class DiagnosisEngine:
    """All components of all robots, stepped as evidence arrives."""

    def __init__(self, config: LoadedConfig):
        self.config = config
        self.settings = config.settings
        self.components: dict[tuple[str, str], Component] = {}
        #: the same components by robot, then name: a robot's state reads its own, not every component
        self._by_robot: dict[str, dict[str, Component]] = {}
        self.agents_gone: set[str] = set()
        self.agents_up: set[str] = set()  # a robot whose agent is up is in the fleet, components or not
        self.wall_offset = 0.0  # wall time minus monotonic time; see the module docstring
        self.refused_components = 0  # beyond max_components: counted, not tracked
        self.refused_future = 0  # stamped more than max_clock_ahead ahead of this clock
        self.forgotten_components = 0
        #: named in a robot's structure: never forgotten, the robot needs them
        self._structured = {
            (robot, leaf) for robot, rc in config.config.robots.items() for leaf in rc.structure.leaves()
        }
        #: the counters of forgotten components, so that totals over all
        #: components never go down (see :meth:`counter_totals`)
        self.forgotten = ComponentCounters()
        # taken only to forget and to add up totals (never per observation),
        # so that a component being forgotten is counted once, not twice or never
        self._totals_lock = threading.Lock()

    # ----------------------------------------------------------- evidence
    def _prepare(self, obs: Observation, now: float) -> Estimate | None | _Due:
        """:meth:`observe` up to the plug-in's step: the estimate or None when it ends there, else what to step."""
        ahead = obs.t - (now + self.wall_offset)
        if ahead > self.settings.max_clock_ahead:
            # before the component is looked up: such a stamp creates nothing
            self.refused_future += 1
            if worth_logging(self.refused_future):
                log.warning(
                    "refused an observation of %s/%s stamped %.0f s ahead of this clock (max_clock_ahead %g s; %d so far)",
                    obs.robot, obs.component, ahead, self.settings.max_clock_ahead, self.refused_future,
                )
            return None
        comp = self._component(obs.robot, obs.component, now)
        if comp is None:
            return None
        c = comp.counters
        c.observations += 1
        if not self._in_sequence(comp, obs, now):
            return None
        comp.intervals.append(obs.interval)
        comp.longest_interval = max(comp.intervals)
        comp.last_seq = obs.seq
        comp.last_source_t = obs.t
        comp.incarnation = obs.incarnation
        comp.last_evidence = now
        comp.awaiting_evidence = False
        evidence = dict(obs.metrics)
        evidence["alive"] = 1.0 if obs.alive else 0.0
        assert comp.deriver is not None
        evidence = comp.deriver.derive(now, evidence)
        if comp.plugin is None:
            if comp.error:  # the model could not be compiled: nothing to diagnose with
                return self._publish(comp, self._warmup_estimate(comp, now, obs))
            assert comp.warm is not None
            if obs.alive:
                comp.not_running_since = None
            elif comp.not_running_since is None:
                comp.not_running_since = now
            comp.warm.add(evidence, obs.alive, now)
            if not (comp.warm.done(now) and self._start(comp, now)):
                return self._publish(comp, self._warmup_estimate(comp, now, obs))
        return _Due(comp, self._used(comp, evidence), evidence, obs.alive, obs.seq)

    def observe(self, obs: Observation, now: float) -> Estimate | None:
        """Take one observation into account; returns the component's new estimate.

        None when the observation is not used: out of order, or a new
        component beyond ``max_components``.
        """
        due = self._prepare(obs, now)
        if not isinstance(due, _Due):
            return due
        return self._finish(due, self._step(due.comp, due.used, now, due.seq), now)

    def observe_many(
        self, observations: Sequence[Observation], now: float,
        on_error: Callable[[Observation, Exception], None] | None = None,
    ) -> list[Estimate | None]:
        """:meth:`observe` of a burst, in order, with the plug-ins stepped together.

        The components due a step are stepped with one call of their
        plug-in's ``step_many`` per plug-in class that ``steps_together``
        (the QBFD filter's batched form; the others one by one), then each
        goes on as in :meth:`observe`. A component seen a
        second time in the burst first has the steps gathered so far taken,
        so its observations apply in order. An observation whose handling
        raises is None in the result and given to ``on_error``; the others
        are not affected. Without ``on_error`` the first such error is
        raised, once what was taken in before it has been stepped (no
        observation is left counted and ordered but never stepped), and the
        observations after it are not taken in.
        """
        out: list[Estimate | None] = [None] * len(observations)
        pending: list[tuple[int, _Due]] = []
        seen: set[tuple[str, str]] = set()
        errors: list[Exception] = []

        def failed(i: int, exc: Exception) -> None:
            out[i] = None
            if on_error is None:
                errors.append(exc)
            else:
                on_error(observations[i], exc)

        for i, obs in enumerate(observations):
            key = (obs.robot, obs.component)
            if key in seen:
                self._step_pending(pending, out, now, failed)
                pending, seen = [], set()
            if errors:
                break
            seen.add(key)
            try:
                due = self._prepare(obs, now)
            except Exception as exc:
                failed(i, exc)  # without on_error: the check above ends the burst
                continue
            if isinstance(due, _Due):
                pending.append((i, due))
            else:
                out[i] = due
        self._step_pending(pending, out, now, failed)
        if errors:
            raise errors[0]
        return out

    def _step_pending(self, pending: list[tuple[int, _Due]], out: list[Estimate | None], now: float,
                      failed: Callable[[int, Exception], None]) -> None:
        """Step what :meth:`observe_many` gathered, then finish each (its result in ``out``)."""
        stepped: list[tuple[int, _Due, Estimate]] = []
        by_class: dict[type, list[tuple[int, _Due]]] = {}
        for i, due in pending:
            by_class.setdefault(type(due.comp.plugin), []).append((i, due))
        for cls, group in by_class.items():
            results = None
            if len(group) > 1 and cls.steps_together():
                dts = [self._elapsed(due.comp, now) for _, due in group]
                try:
                    results = cls.step_many([due.comp.plugin for _, due in group],
                                            [due.used or None for _, due in group], dts)
                except Exception:
                    # none stepped (step_many's contract): each on its own below, so that only a failing
                    # one is isolated
                    results = None
                if results is not None and len(results) != len(group):
                    # they did step, but which result is whose is unknown: each reads its plug-in failed
                    wrong = ValueError(f"step_many returned {len(results)} estimates for {len(group)} plug-ins")
                    for i, due in group:
                        due.comp.last_step = now
                        stepped.append((i, due, self._failed(due.comp, wrong, now, due.seq)))
                    continue
            if results is None:
                stepped += [(i, due, self._step(due.comp, due.used, now, due.seq)) for i, due in group]
                continue
            for (i, due), result in zip(group, results):
                due.comp.last_step = now
                stepped.append((i, due, self._stepped(due.comp, result, now, due.seq)))
        for i, due, estimate in stepped:
            try:
                out[i] = self._finish(due, estimate, now)
            except Exception as exc:
                failed(i, exc)

    def _used(self, comp: Component, evidence: dict[str, float]) -> dict[str, float]:
        """What of the evidence the component's model reads (after demand gating); counts it as applied."""
        assert comp.plugin is not None and comp.deriver is not None
        names = comp.plugin.model.observation_names
        used = {k: v for k, v in comp.deriver.gate(evidence).items() if k in names}
        if used:
            comp.counters.applied += 1
        return used

    def _finish(self, due: _Due, estimate: Estimate, now: float) -> Estimate:
        """After the step: relearning or adapting the baseline."""
        comp = due.comp
        if comp.relearn is not None:
            return self._relearn(comp, due.evidence, due.alive, estimate, now)
        self._adapt(comp, due.evidence, estimate, now)
        return estimate

    def due(self, est: Estimate) -> bool:
        """Whether the latest estimate of a component is to be published now (see ``publish_change``).

        At once when its level, detection, diagnosis or staleness differs
        from the one last published, or its p_failure moved by more than
        ``publish_change``; otherwise once a slice has passed since that
        one. An estimate held back is published by :meth:`tick` within a
        slice, unless a later one replaced it meanwhile. The caller
        publishes what is due and tells :meth:`published`.
        """
        comp = self.components.get((est.robot, est.component))
        last = None if comp is None else comp.published
        return (
            last is None
            or self.settings.publish_change == 0
            or est.level != last.level
            or est.diagnosis != last.diagnosis
            or est.stale != last.stale
            or est.detection != last.detection
            or abs(est.p_failure - last.p_failure) > self.settings.publish_change
            or est.t - last.t >= self.settings.slice
        )

    def published(self, est: Estimate) -> None:
        """``est`` went out: what :meth:`due` and :meth:`tick` compare with from now on."""
        comp = self.components.get((est.robot, est.component))
        if comp is not None:
            comp.published = est
            comp.last_publish = est.t - self.wall_offset

    def tick(self, now: float, components: Iterable[Component] | None = None) -> list[Estimate]:
        """What is to be published without new evidence: staleness, held-back estimates, heartbeats.

        Called at least once per slice by the service, over every component
        (``components`` lets it take them in chunks). An estimate whose
        staleness changed is re-stamped and returned; a held-back one (see
        :meth:`due`) once a slice has passed since the last publication; and
        one that nothing changed is re-stamped every ``republish_every`` s.
        Without evidence the belief stays where the last evidence left it: the
        time elapsed is predicted over with the next observation
        (:meth:`_step`), never by itself, so the model's recovery rates cannot
        carry a failing component, least of all a stale one, towards ok.
        """
        out = []
        slice_s = self.settings.slice
        heartbeat = self.settings.republish_every
        for comp in self.components.values() if components is None else components:
            est = comp.estimate
            if est is None:
                continue
            since = now - comp.last_publish
            if self._is_stale(comp, now) != est.stale or since >= heartbeat:
                out.append(self._publish(comp, self._restamp(comp, now)))
            elif est is not comp.published and since >= slice_s:
                out.append(est)
        return out

    def forget(self, now: float) -> list[Component]:
        """Drop the components without evidence for ``forget_after`` seconds; returns them.

        A component that went away (its agent stopped, or no longer watches
        it) is STALE first and forgotten later, so that what is published
        about the fleet, and the series of the metrics endpoint, do not grow
        forever with components that are gone. One that comes back later
        starts again with a warm-up.
        """
        limit = self.settings.forget_after
        if not limit:
            return []
        gone = [
            c for c in self.components.values()
            if now - c.last_evidence > limit and self._is_stale(c, now) and (c.robot, c.name) not in self._structured
        ]
        for i, comp in enumerate(gone):
            with self._totals_lock:
                self.remove(comp.robot, comp.name)
                self.forgotten.add(comp.counters)
                self.forgotten_components += 1
            if i < _FORGET_LOGGED:
                log.info("forgot %s/%s: no evidence for %.0f s", comp.robot, comp.name, now - comp.last_evidence)
        if len(gone) > _FORGET_LOGGED:  # thousands of invented names go at once: one line, not thousands
            log.info("forgot %d more components without evidence for over %.0f s", len(gone) - _FORGET_LOGGED, limit)
        return gone

    def counter_totals(self) -> ComponentCounters:
        """The counters summed over every component ever tracked, forgotten ones included."""
        total = ComponentCounters()
        with self._totals_lock:
            total.add(self.forgotten)
            # one C call, so a component the loop adds meanwhile cannot break the iteration
            components = list(self.components.values())
        for comp in components:
            total.add(comp.counters)
        return total

    def agent_alive(self, robot: str, alive: bool, now: float) -> list[Estimate]:
        """The robot's agent liveliness token appeared or vanished.

        An agent that comes back leaves its components STALE until it sends
        them new observations: what they read before it went is no news.
        """
        if alive:
            if robot in self.agents_gone:
                for c in self.components.values():
                    if c.robot == robot:
                        c.awaiting_evidence = True
            self.agents_gone.discard(robot)
            self.agents_up.add(robot)
        else:
            self.agents_gone.add(robot)
            self.agents_up.discard(robot)
        return [self._publish(c, self._restamp(c, now)) for c in self.components.values() if c.robot == robot and c.estimate]

    def reset_baseline(self, robot: str, name: str, now: float) -> str | None:
        """Learn the component's baseline again (it was learned from a bad period); None if unknown.

        A component still warming up starts its warm-up again. One with a
        plug-in keeps it, so it is never blind, while a new warm-up runs
        beside it (:meth:`_relearn`). Returns what was done, in words.
        """
        comp = self.components.get((robot, name))
        if comp is None:
            return None
        if not comp.rule.model.needs_baseline:
            return f"{robot}/{name}: model {comp.rule.model.source} learns no baseline, nothing to reset"
        warm = self.new_warmup(comp.rule)
        if comp.plugin is None:
            comp.warm, comp.not_running_since, comp.error = warm, None, ""
            what = "its warm-up starts again"
        else:
            comp.relearn = warm
            what = "the current model diagnoses while a new warm-up learns, only while it reads no failure"
        log.info("%s/%s: baseline reset: %s", robot, name, what)
        return f"baseline of {robot}/{name} reset: {what} ({self.settings.warmup:g} s, {self.settings.warmup_min_samples} samples at least)"

    def _relearn(
        self, comp: Component, evidence: dict[str, float], alive: bool, estimate: Estimate, now: float
    ) -> Estimate:
        """A new baseline learned beside the running plug-in, which it replaces once complete.

        A sample is learned only from a running process that the running
        plug-in does not believe failed, so a failure is never learned as
        normal; the swap waits for such a step too. The belief is carried
        over when the new plug-in can take it.
        """
        warm = comp.relearn
        assert warm is not None and comp.plugin is not None and comp.deriver is not None
        if not alive or estimate.detection == "failure":
            return estimate
        warm.add(evidence, True, now)
        if not warm.done(now):
            return estimate
        comp.relearn = None
        previous = comp.plugin
        try:
            result = comp.rule.model.compile(warm.baseline)
            plugin = create(comp.rule.plugin, result.model, comp.rule.settings)
        except Exception as exc:  # the new baseline does not fit: keep the model in use
            log.error("%s/%s: new baseline not used: %s", comp.robot, comp.name, exc)
            return estimate
        try:
            plugin.restore(previous.snapshot())
        except Exception:  # another plug-in or other states: the new one starts from its prior
            pass
        comp.plugin = plugin
        comp.deriver.use_model(result.model)
        if self.settings.adapt_every > 0:
            comp.adapted = warm.baseline.window(self.settings.adapt_window)
            comp.last_adapt = now
        log.info("%s/%s: new baseline in use (%d samples)", comp.robot, comp.name, warm.samples)
        return estimate

    # ------------------------------------------------------------ helpers
    def _in_sequence(self, comp: Component, obs: Observation, now: float) -> bool:
        """Whether ``obs`` follows what was used of the component so far; counts why not.

        A sequence number at or below the last one is out of order, unless
        the agent restarted: another incarnation, or (from agents that send
        none, before and now) a later source time. One further ahead than
        ``max_seq_jump`` is refused too. So no single observation, forged or
        not, can make the ones after it look old; and should one that was
        used anyway do so (a jump within the bound, a stamp within
        ``max_clock_ahead``), the stream refused since is taken up again
        once it has gone on consistently for :data:`RESYNC_SAMPLES`
        observations over :data:`RESYNC_SECONDS` with nothing used between:
        a real agent's samples are locked out for a few seconds, never for good.
        """
        c = comp.counters
        refused = ""  # the counter of the reason, if refused
        if comp.last_seq is None:
            pass
        elif obs.incarnation is not None and obs.incarnation != comp.incarnation:
            c.agent_restarts += 1  # a new agent process: its seq and t say nothing about the old one's
        elif obs.seq <= comp.last_seq:
            # a lower sequence number with a later source time from an agent
            # without incarnations: it restarted and counts from 0 again
            if obs.t > comp.last_source_t and obs.incarnation is None and comp.incarnation is None:
                c.agent_restarts += 1
            else:
                refused = "out_of_order"
        elif obs.seq - comp.last_seq > self.settings.max_seq_jump:
            refused = "seq_jumps"
        else:
            c.seq_gaps += obs.seq - comp.last_seq - 1
        if not refused:
            comp.pending = None
            return True
        stream = comp.pending
        if stream is None or not stream.continued_by(obs, self.settings.max_seq_jump):
            comp.pending = _Stream(obs.incarnation, obs.seq, obs.t, 1, now)
        else:
            stream.seq, stream.t, stream.count = obs.seq, obs.t, stream.count + 1
            if stream.count >= RESYNC_SAMPLES and now - stream.since >= RESYNC_SECONDS:
                comp.pending = None
                c.resyncs += 1
                if worth_logging(c.resyncs):
                    log.warning(
                        "%s/%s: observations taken up again from seq %d after %d refused in a row",
                        comp.robot, comp.name, obs.seq, stream.count - 1,
                    )
                return True
        setattr(c, refused, getattr(c, refused) + 1)
        return False

    def _component(self, robot: str, name: str, now: float) -> Component | None:
        key = (robot, name)
        comp = self.components.get(key)
        if comp is None:
            if len(self.components) >= self.settings.max_components:
                # memory stays bounded whatever names publishers invent
                self.refused_components += 1
                return None
            rule = self.config.rule_for(robot, name)
            comp = Component(robot, name, rule)
            comp.warm = self.new_warmup(rule)
            loaded = rule.model
            wanted = loaded.spec.observations if loaded.spec is not None else loaded.compiled.observation_names
            comp.deriver = EvidenceDeriver(wanted)
            self.components[key] = comp
            self._by_robot.setdefault(robot, {})[name] = comp
            log.info("new component %s/%s: model %s, plug-in %s", robot, name, rule.model.source, rule.plugin)
            if not rule.model.needs_baseline:
                self._start(comp, now)
        return comp

    def new_warmup(self, rule: ResolvedRule) -> WarmUp:
        """A warm-up for a component of ``rule``, recording only what compiling its model reads."""
        return WarmUp(self.settings.warmup, self.settings.warmup_min_samples, keep=rule.model.needs_baseline)

    def _start(self, comp: Component, now: float) -> bool:
        """Compile the model (with the learned baseline) and create the plug-in; False if that fails."""
        try:
            assert comp.warm is not None and comp.deriver is not None
            result = comp.rule.model.compile(comp.warm.baseline if comp.rule.model.needs_baseline else None)
            plugin = create(comp.rule.plugin, result.model, comp.rule.settings)
        except Exception as exc:  # a model that does not fit this component: ERROR, never stuck in warm-up
            comp.error = f"model {comp.rule.model.source} could not be used: {exc}"[:500]
            log.error("%s/%s: %s", comp.robot, comp.name, comp.error)
            return False
        for name, why in result.dropped.items():
            # info, not warning: a server without topics has no message rate, every time, by design
            log.info("%s/%s: observation %r left out of the model: %s", comp.robot, comp.name, name, why)
        comp.plugin = plugin
        comp.deriver.use_model(result.model)
        comp.last_step = now
        if comp.rule.model.needs_baseline and self.settings.adapt_every > 0:
            comp.adapted = comp.warm.baseline.window(self.settings.adapt_window)
            # components that started together (a fleet, a restart) adapt at different moments, not
            # all in the same slice: a fixed share of the period by their name
            share = zlib.crc32(f"{comp.robot}/{comp.name}".encode()) / 2**32
            comp.last_adapt = now - share * self.settings.adapt_every
        return True

    def _adapt(self, comp: Component, evidence: dict[str, float], estimate: Estimate, now: float) -> None:
        """Let the baseline follow slow changes of normal operation while the component is confidently OK."""
        if comp.adapted is None or comp.plugin is None:
            return
        if estimate.level != "OK" or estimate.p_failure >= self.settings.adapt_p_failure or evidence.get("alive") == 0.0:
            return
        needed = comp.warm.keep if comp.warm is not None and comp.warm.keep is not None else ()
        comp.adapted.add({k: v for k, v in evidence.items() if k in needed})
        if now - comp.last_adapt < self.settings.adapt_every:
            return
        comp.last_adapt = now
        try:
            snapshot = comp.plugin.snapshot()
        except NotImplementedError:
            comp.adapted = None  # a plug-in that cannot carry its belief over keeps its first model
            return
        try:
            result = comp.rule.model.compile(comp.adapted)
            plugin = create(comp.rule.plugin, result.model, comp.rule.settings)
            plugin.restore(snapshot)
        except Exception as exc:  # the adapted baseline does not fit: keep the model in use
            log.warning("%s/%s: baseline not adapted: %s", comp.robot, comp.name, exc)
            return
        assert comp.deriver is not None
        comp.plugin = plugin
        comp.deriver.use_model(result.model)

    def _elapsed(self, comp: Component, now: float) -> float:
        # a gap in the evidence longer than staleness is not predicted over:
        # what happened meanwhile is unknown, and the model's recovery rates
        # alone would carry a failure towards ok
        return min(max(0.0, now - comp.last_step), self.stale_after(comp))

    def _step(self, comp: Component, evidence: dict[str, float] | None, now: float, seq: int | None) -> Estimate:
        assert comp.plugin is not None
        dt = self._elapsed(comp, now)
        comp.last_step = now
        try:
            est = comp.plugin.step(evidence or None, dt)
        except Exception as exc:
            return self._failed(comp, exc, now, seq)
        return self._stepped(comp, est, now, seq)

    def _stepped(self, comp: Component, est: PluginEstimate, now: float, seq: int | None) -> Estimate:
        """The estimate of a component whose plug-in just returned ``est``."""
        try:
            comp.last_plugin_estimate = check_plugin_estimate(est)  # the estimate itself is not validated again
            comp.error = ""
            estimate = self._estimate(comp, now, seq)
        except Exception as exc:
            return self._failed(comp, exc, now, seq)
        return self._publish(comp, estimate)

    def _failed(self, comp: Component, exc: Exception, now: float, seq: int | None) -> Estimate:
        """A failing plug-in is isolated: ERROR for this component only."""
        comp.counters.plugin_errors += 1
        comp.last_plugin_estimate = None
        comp.error = f"plug-in {comp.rule.plugin} failed: {type(exc).__name__}: {exc}"[:500]
        if comp.counters.plugin_errors <= 3 or comp.counters.plugin_errors % 1000 == 0:
            log.error("%s/%s: %s", comp.robot, comp.name, comp.error)
        return self._publish(comp, self._estimate(comp, now, seq))

    def stale_after(self, comp: Component) -> float:
        """The configured limit, or three times the longest recent sampling interval (at least 15 s)."""
        if self.settings.stale_after is not None:
            return self.settings.stale_after
        return max(15.0, 3.0 * comp.longest_interval)

    def _is_stale(self, comp: Component, now: float) -> bool:
        return (
            comp.robot in self.agents_gone
            or comp.awaiting_evidence
            or now - comp.last_evidence > self.stale_after(comp)
        )

    def _stale_reason(self, comp: Component, now: float) -> str:
        if comp.robot in self.agents_gone:
            return "agent gone"
        if comp.awaiting_evidence:
            return "agent back, no new evidence yet"
        return f"no evidence for {now - comp.last_evidence:.0f} s"

    def _estimate(self, comp: Component, now: float, seq: int | None) -> Estimate:
        est = comp.last_plugin_estimate
        stale = self._is_stale(comp, now)
        assert comp.plugin is not None
        if est is None:
            states = comp.plugin.states
            posterior = {s: float(p) for s, p in zip(states, comp.plugin.model.prior)}
            p_failure, detection, diagnosis = 1.0 - posterior[states[0]], "ok", states[0]
        else:
            posterior, p_failure, detection, diagnosis = est.posterior, est.p_failure, est.detection, est.diagnosis
        message = ""
        if comp.error:
            level, message = "ERROR", comp.error
        elif stale:
            # the last evidenced diagnosis and p_failure stay: the level says they are old
            level, message = "STALE", self._stale_reason(comp, now)
        elif detection == "failure":
            level, message = "ERROR", f"{diagnosis} (p_failure {p_failure:.2f})"
        elif p_failure >= self.settings.warn_p_failure:
            level, message = "WARN", f"uncertain (p_failure {p_failure:.2f})"
        else:
            level = "OK"
        if comp.relearn is not None:
            note = f"learning a new baseline: {comp.relearn.samples} samples, {comp.relearn.left(now):.0f} s left"
            message = f"{message}; {note}" if message else note
        return estimate_of(
            robot=comp.robot,
            component=comp.name,
            t=now + self.wall_offset,
            plugin=comp.rule.plugin,
            posterior=posterior,
            p_failure=min(1.0, max(0.0, p_failure)),
            detection=detection,
            diagnosis=diagnosis,
            level=level,
            stale=stale,
            obs_seq=seq,
            message=message,
            evidence_t=(comp.last_evidence + self.wall_offset) if comp.last_evidence else None,
        )

    def _warmup_estimate(self, comp: Component, now: float, obs: Observation | None) -> Estimate:
        """Before the plug-in exists: WARN while warming up, ERROR if the model could not be used."""
        assert comp.warm is not None
        stale = self._is_stale(comp, now)
        # known up to the last evidence only: a stale component's process may be back by now
        seen_until = comp.last_evidence if stale else now
        down_for = seen_until - comp.not_running_since if comp.not_running_since is not None else 0.0
        if comp.error:
            # nothing to diagnose with: raise the alarm rather than read as healthy
            p_failure, detection, diagnosis, level, message = 1.0, "failure", "unknown", "ERROR", comp.error
        elif down_for >= self.stale_after(comp):
            # no process to learn from for this long: that is a failure to report,
            # not a warm-up to wait for (the model cannot weigh it without a baseline)
            states = comp.rule.model.states
            diagnosis = "crash" if "crash" in states else "unknown"
            p_failure, detection = 1.0, "failure"
            if stale:  # the last evidenced diagnosis stays, its level says it is old
                level = "STALE"
                message = f"{self._stale_reason(comp, now)}; the process was not running for {down_for:.0f} s before"
            else:
                level = "ERROR"
                message = f"the process has not been running for {down_for:.0f} s (no baseline learned yet)"
        else:
            p_failure, detection, diagnosis, level = 0.0, "ok", "ok", "STALE" if stale else "WARN"
            if obs is not None and not obs.alive:
                message = "warming up: the process is not running"
            else:
                message = f"warming up: {comp.warm.samples} samples, {comp.warm.left(now):.0f} s left"
        return estimate_of(
            robot=comp.robot,
            component=comp.name,
            t=now + self.wall_offset,
            plugin=comp.rule.plugin,
            posterior={},
            p_failure=p_failure,
            detection=detection,
            diagnosis=diagnosis,
            level=level,
            stale=stale,
            obs_seq=comp.last_seq,
            message=message,
            evidence_t=(comp.last_evidence + self.wall_offset) if comp.last_evidence else None,
        )

    def _restamp(self, comp: Component, now: float) -> Estimate:
        if comp.plugin is None:
            return self._warmup_estimate(comp, now, None)
        return self._estimate(comp, now, comp.last_seq)

    def _publish(self, comp: Component, est: Estimate) -> Estimate:
        """``est`` is the component's latest estimate (published or held back: see :meth:`due`)."""
        comp.estimate = est
        return est

    # ------------------------------------------------------ recombination
    def robots(self) -> list[str]:
        """Robots with a component, named in the configuration, or whose agent is up."""
        return sorted(self._by_robot.keys() | set(self.config.config.robots) | self.agents_up)

    def robot_state(self, robot: str, now: float) -> RobotState:
        return self.robot_states([robot], now)[0]

    def robot_states(self, robots: Iterable[str], now: float) -> list[RobotState]:
        """The states of ``robots``, in one pass over the components (not one per robot)."""
        groups = self.components_of(robots)
        return [self.robot_state_of(robot, comps, now) for robot, comps in groups.items()]

    def components_of(self, robots: Iterable[str]) -> dict[str, dict[str, Component]]:
        """The components of each of ``robots``, by name."""
        return {r: self._by_robot.get(r, {}) for r in robots}

    def remove(self, robot: str, name: str) -> None:
        """Drop one component (the caller holds ``_totals_lock`` and keeps its counters if it must)."""
        del self.components[(robot, name)]
        group = self._by_robot.get(robot)
        if group is not None:
            group.pop(name, None)
            if not group:
                del self._by_robot[robot]

    def robot_state_of(self, robot: str, comps: dict[str, Component], now: float) -> RobotState:
        """The state of ``robot`` from its components ``comps`` (see :meth:`components_of`)."""
        return self._robot_state(robot, comps, now)

    def _robot_state(self, robot: str, comps: dict[str, Component], now: float) -> RobotState:
        configured = self.config.config.robots.get(robot)
        structure: Gate | None = configured.structure if configured else (any_of(comps) if comps else None)
        children = {
            name: ChildState(c.estimate.p_failure, c.estimate.level) for name, c in comps.items() if c.estimate
        }
        if structure is None:
            # its agent is up, yet no component has reported: nothing known, no failure claimed
            result_p, level, missing = 0.0, "STALE", ()
        else:
            r = evaluate(structure, children)
            result_p, level, missing = r.p_failure, r.level, r.missing
        levels = {n: c.estimate.level for n, c in comps.items() if c.estimate}
        for m in missing:
            levels.setdefault(m, "STALE")
        failed = {n for n, c in comps.items() if c.estimate and c.estimate.detection == "failure"}
        stale = {n for n, lv in levels.items() if lv == "STALE"}
        listed, omitted = _fit(levels, {n: c.estimate.p_failure for n, c in comps.items() if c.estimate}, failed | stale)
        if omitted:
            levels = {n: levels[n] for n in listed}
        message = _abridged("never seen", missing) if missing else ("no component has reported yet" if not comps else "")
        # built here from validated names and levels, not validated again: that cost 140 µs at 200
        # components (every name's pattern checked), construction 8 µs; the numbers made plain and in range
        result_p = min(1.0, max(0.0, float(result_p)))
        return RobotState.model_construct(
            robot=robot,
            t=now + self.wall_offset,
            p_failure=result_p,
            level=level,
            detection="failure" if result_p >= 0.5 else "ok",
            components=levels,
            failed=sorted(failed.intersection(levels)),
            stale=sorted(stale.intersection(levels)),
            message=message,
            omitted=omitted,
        )

    def fleet_state(self, robot_states: Iterable[RobotState], now: float) -> FleetState:
        states = {r.robot: r for r in robot_states}
        structure = self.config.config.fleet.structure or (any_of(states) if states else None)
        if structure is not None:
            r = evaluate(structure, {n: ChildState(s.p_failure, s.level) for n, s in states.items()})
            p, level = r.p_failure, r.level
        else:
            p, level = 0.0, "STALE"
        robots = {n: s.level for n, s in states.items()}
        listed, omitted = _fit(robots, {n: s.p_failure for n, s in states.items()}, set())
        # built from robot states already validated (ours, or decoded from a shard): not validated again
        return FleetState.model_construct(
            t=now + self.wall_offset,
            p_failure=min(1.0, max(0.0, float(p))),
            expected_failed=max(0.0, float(expected_failed(s.p_failure for s in states.values()))),
            level=level if states else worst([]),
            robots={n: robots[n] for n in listed} if omitted else robots,
            omitted=omitted,
        )

    # --------------------------------------------------------------- hints
    def hints(self, now: float, components: Iterable[Component] | None = None) -> list[Hint]:
        """Ask agents for faster sampling of components that are uncertain or failing."""
        out = []
        s = self.settings
        for comp in self.components.values() if components is None else components:
            est = comp.estimate
            if est is None or est.stale or comp.plugin is None:
                continue
            if est.p_failure < s.hint_p_failure and est.level == "OK":
                continue
            if now - comp.last_hint < s.hint_ttl / 2:
                continue
            comp.last_hint = now
            out.append(
                Hint.model_construct(  # of a component's validated names and settings: not validated again
                    robot=comp.robot,
                    component=comp.name,
                    t=now + self.wall_offset,
                    interval=s.hint_interval,
                    ttl=s.hint_ttl,
                    reason=f"{est.level.lower()}: p_failure {est.p_failure:.2f}",
                )
            )
        return out
