"""What the web page shows, kept as plain data: the latest fleet, robot and component states.

The :class:`Board` knows nothing of zenoh or HTTP. It is fed decoded messages
with the time they arrived (the web server's monotonic clock) and answers with
JSON-ready dicts: a :meth:`~Board.snapshot` for a page that connects, the
:meth:`~Board.take_changes` since the last call for the pages already
connected, and the :meth:`~Board.diagnoser_status`.

Two clocks, kept apart on purpose:

* the stamps ``t`` of the messages are the diagnoser's wall clock. The
  p_failure series and its time window are read on that clock only, so a
  browser or web host whose clock is off draws the same lines;
* whether the diagnoser is alive is judged as ``qbfd watch`` judges it
  (:class:`~qbfd.common.client.WatchView`, so the page and the terminal say
  the same words): gone when its liveliness token left, silent ("no update
  for N s") when its fleet states stopped *arriving* here (monotonic), never
  by their stamps.
"""

from __future__ import annotations

import bisect
from typing import Any, Iterable

from qbfd.common import keys
from qbfd.common.client import WatchView
from qbfd.common.schema import Estimate, FleetState, RobotState


def _body(msg: Estimate | RobotState | FleetState) -> dict[str, Any]:
    body = msg.model_dump(mode="json")
    body.pop("v", None)
    return body


def component_view(est: Estimate) -> dict[str, Any]:
    """An estimate as the page reads it, with ``warming_up``: no belief yet, nothing found wrong."""
    view = _body(est)
    view["warming_up"] = not est.posterior and est.detection == "ok"
    return view


class Board:
    """The latest state of everything the diagnoser publishes, and p_failure over a time window.

    Parameters
    ----------
    window:
        Seconds of p_failure kept per component, on the diagnoser's clock.
    silent_after:
        Seconds without a fleet state after which the diagnoser counts as
        silent ("no update for N s"); raised to three times the longest
        recent gap between fleet states, so a diagnoser with a long slice is
        not called silent between two of its regular publications.
    started:
        When the web server started (monotonic s): a diagnoser never heard
        of is gone ``silent_after`` s after it.
    max_points:
        At most this many points per component series (the oldest go first).
    """

    def __init__(self, window: float = 300.0, silent_after: float = 5.0, started: float = 0.0, max_points: int = 600):
        self.window = window
        self.started = started
        self.max_points = max_points
        self.fleet: FleetState | None = None
        self.robots: dict[str, RobotState] = {}
        self.estimates: dict[tuple[str, str], Estimate] = {}
        #: (t, p_failure) per component, sorted by t, on the diagnoser's clock
        self.series: dict[tuple[str, str], list[tuple[float, float]]] = {}
        #: the newest diagnoser stamp seen: the right end of every series
        self.now_t: float | None = None
        #: the diagnoser's presence: its liveliness token and the arrival of its fleet states
        self.presence = WatchView(started, silent_after)
        self._fleet_changed = False
        self._robots_changed: set[str] = set()
        self._new_points: dict[tuple[str, str], list[tuple[float, float]]] = {}
        self._components_changed: set[tuple[str, str]] = set()

    # -------------------------------------------------------------- intake
    def apply(self, msg: Any, arrived: float) -> None:
        """Take one decoded message (anything else is ignored) that arrived at ``arrived``."""
        if isinstance(msg, Estimate):
            self._apply_estimate(msg)
        elif isinstance(msg, RobotState):
            self.robots[msg.robot] = msg
            self._robots_changed.add(msg.robot)
            self._advance(msg.t)
        elif isinstance(msg, FleetState):
            self.presence.add(keys.FLEET_KEY, msg, arrived)
            self.fleet = msg
            self._fleet_changed = True
            self._advance(msg.t)

    def merge_history(self, estimates: Iterable[Estimate]) -> None:
        """Older estimates (a ``?history=N`` reply) join the series; the latest estimate stays the newest seen."""
        for est in estimates:
            key = (est.robot, est.component)
            latest = self.estimates.get(key)
            if latest is None or est.t > latest.t:
                self.estimates[key] = est
                self._components_changed.add(key)
            self._add_point(key, est.t, est.p_failure)
            self._advance(est.t)
        self._trim_all()

    def _apply_estimate(self, est: Estimate) -> None:
        key = (est.robot, est.component)
        latest = self.estimates.get(key)
        if latest is None or est.t >= latest.t:
            self.estimates[key] = est
            self._components_changed.add(key)
        if self._add_point(key, est.t, est.p_failure):
            self._new_points.setdefault(key, []).append((est.t, est.p_failure))
        self._advance(est.t)
        self._trim(key)

    def _add_point(self, key: tuple[str, str], t: float, p: float) -> bool:
        """Insert (t, p) in time order; False when a point at t is there already (history and live overlap)."""
        points = self.series.setdefault(key, [])
        if points and t > points[-1][0]:
            points.append((t, p))
            return True
        i = bisect.bisect_left(points, (t, -1.0))
        if i < len(points) and points[i][0] == t:
            return False
        points.insert(i, (t, p))
        return True

    def _advance(self, t: float) -> None:
        if self.now_t is None or t > self.now_t:
            self.now_t = t

    def _trim(self, key: tuple[str, str]) -> None:
        points = self.series[key]
        if self.now_t is not None:
            cut = bisect.bisect_left(points, (self.now_t - self.window, -1.0))
            if cut:
                del points[:cut]
        if len(points) > self.max_points:
            del points[: len(points) - self.max_points]

    def _trim_all(self) -> None:
        for key in self.series:
            self._trim(key)

    # ------------------------------------------------------------- outputs
    def diagnoser_token(self, present: bool, now: float) -> None:
        """The diagnoser's liveliness token appeared (``present``) or left, at ``now`` (monotonic s)."""
        self.presence.token(keys.DIAGNOSER_KEY, present, now)

    def diagnoser_status(self, now: float) -> dict[str, Any]:
        """Is the diagnoser there (``now``: monotonic s): ``state`` alive, waiting, silent or gone, and the words of
        ``qbfd watch`` for it; ``age``: seconds since its last fleet state (or since the start, before any)."""
        message = self.presence.status(now)
        if message.startswith("diagnoser up"):
            state = "alive"
        elif message.startswith("waiting"):
            state = "waiting"
        elif message.startswith("no update"):
            state = "silent"  # its token is there (or never was), its fleet states stopped
        else:
            state = "gone"  # its token left, none was ever heard of, or this side lost its router
        arrived = self.presence.arrived
        age = max(0.0, now - (self.started if arrived is None else arrived))
        return {"state": state, "age": age, "message": message}

    def _components(self, which: Iterable[tuple[str, str]], points: dict[tuple[str, str], list]) -> dict[str, Any]:
        out = {}
        for key in sorted(which):
            est = self.estimates.get(key)
            if est is None:
                continue
            view = component_view(est)
            view["points"] = [list(p) for p in points.get(key, ())]
            out[f"{key[0]}/{key[1]}"] = view
        return out

    def snapshot(self, now: float) -> dict[str, Any]:
        """Everything, for a page that has just connected (series included)."""
        self._trim_all()
        return {
            "window": self.window,
            "now_t": self.now_t,
            "fleet": _body(self.fleet) if self.fleet else None,
            "robots": {name: _body(rs) for name, rs in sorted(self.robots.items())},
            "components": self._components(self.estimates, self.series),
            "diagnoser": self.diagnoser_status(now),
        }

    def take_changes(self) -> dict[str, Any] | None:
        """What changed since the last call (new series points only), or None when nothing did."""
        if not (self._fleet_changed or self._robots_changed or self._components_changed or self._new_points):
            return None
        # a point whose estimate was not the newest (history reordering) still travels
        changed = self._components_changed | set(self._new_points)
        update = {
            "now_t": self.now_t,
            "fleet": _body(self.fleet) if self._fleet_changed and self.fleet else None,
            "robots": {name: _body(self.robots[name]) for name in sorted(self._robots_changed)},
            "components": self._components(changed, self._new_points),
        }
        self._fleet_changed = False
        self._robots_changed.clear()
        self._components_changed.clear()
        self._new_points = {}
        return update
