"""Splitting a fleet over several diagnoser processes: which robots one owns, and the fleet from published states.

Pure: no zenoh here; :mod:`qbfd.diagnoser.service` asks a :class:`Role`
which robots it diagnoses and keeps a :class:`PublishedStates` when it
recombines the fleet. The default role diagnoses every robot and publishes
the fleet from its own robot states, as one process always did.

A process started with ``--shard I/N`` owns the robots whose name's CRC-32
(of its ASCII bytes) is I modulo N: the same on every host, every Python
and every run, unlike :func:`hash`, which is salted per process. One
started with ``--robots GLOB`` owns the robots whose name matches the glob
(:func:`fnmatch.fnmatchcase`; a plain name, or one with ``*``, narrows
its subscriptions too); given both, it owns the robots that match
both, so a site's robots can be split again over several processes. Every
other robot's observations, agent tokens and baseline resets are left to
the process that owns it.

The fleet is then recombined from the robot states every owner publishes,
by a process given ``--fleet`` (a shard that also recombines the fleet) or
``--fleet-only`` (one that diagnoses no robot): :class:`PublishedStates`
keeps the latest state of each robot, marks one not published again for
:data:`STALE_AFTER_SLICES` slices STALE (its owner is gone or cut off) and
forgets it after ``forget_after`` seconds, and the engine's own
:meth:`~qbfd.diagnoser.engine.DiagnosisEngine.fleet_state` recombines them
with the configuration's fleet structure. Several such processes may run
as hot standbys: they recombine the same states with the same code, so
they publish the same fleet state.
"""

from __future__ import annotations

import fnmatch
import re
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable
from urllib.parse import quote

from qbfd.common import keys
from qbfd.common.errors import ConfigError
from qbfd.common.schema import RobotState

__all__ = ["STALE_AFTER_SLICES", "PublishedStates", "Role", "parse_shard", "shard_of", "validate_robot_glob"]

#: A robot state its owner has not published again for this many slices is STALE in the fleet
#: (owners publish every robot's state every slice).
STALE_AFTER_SLICES = 5
#: Robot names whose ownership is remembered (the decision is taken on zenoh's threads for every
#: observation); beyond it the least recently seen are decided again, so invented names cost no memory.
_OWNERSHIP_CACHE = 65_536
#: What a ``--robots`` glob may hold: name characters and fnmatch's ``* ? [ ] !``.
_GLOB_RE = re.compile(r"[A-Za-z0-9_.*?\[\]!-]+")


def shard_of(robot: str, shards: int) -> int:
    """The shard, among ``shards``, that owns ``robot``: CRC-32 of its name modulo ``shards``."""
    return zlib.crc32(robot.encode()) % shards


def parse_shard(text: str) -> tuple[int, int]:
    """``I/N`` as (I, N), with N >= 1 and 0 <= I < N; :class:`ConfigError` naming ``--shard`` otherwise."""
    index, sep, count = text.partition("/")
    try:
        if not sep:
            raise ValueError
        i, n = int(index), int(count)
    except ValueError:
        raise ConfigError(f"--shard: expected I/N (this process's shard I of N, e.g. 0/2), got {text!r}") from None
    if n < 1:
        raise ConfigError(f"--shard {text}: the number of shards N must be at least 1")
    if not 0 <= i < n:
        raise ConfigError(f"--shard {text}: the shard I must be between 0 and N - 1 = {n - 1}")
    return i, n


def validate_robot_glob(glob: str) -> str:
    """A ``--robots`` glob: robot name characters and ``* ? [ ] !`` only; :class:`ConfigError` otherwise."""
    if not glob:
        raise ConfigError("--robots: the glob is empty (it would own no robot)")
    if _GLOB_RE.fullmatch(glob) is None:
        bad = next(c for c in glob if _GLOB_RE.fullmatch(c) is None)
        raise ConfigError(
            f"--robots {glob!r}: {bad!r} is neither in a robot name ({keys.NAME_PATTERN}) nor a glob character (* ? [ ] !)"
        )
    if not _is_glob(glob):
        try:
            keys.validate_name(glob, "robot")
        except ValueError as exc:
            raise ConfigError(f"--robots: {exc}") from None
    return glob


def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")


@dataclass(frozen=True)
class Role:
    """What one diagnoser process does: the robots it diagnoses, and whether it publishes the fleet.

    ``shard`` is (I, N) of ``--shard I/N``, ``robots`` the glob of
    ``--robots``; neither, and not ``fleet_only``, is every robot (the
    default). ``fleet`` recombines the fleet from the robot states the
    other processes publish; ``fleet_only`` does only that.
    """

    shard: tuple[int, int] | None = None
    robots: str | None = None
    fleet: bool = False
    fleet_only: bool = False
    _owns: Callable[[str], bool] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.fleet_only and (self.shard is not None or self.robots is not None or self.fleet):
            raise ConfigError("--fleet-only diagnoses no robot: it takes neither --shard, --robots nor --fleet")
        if self.fleet and self.shard is None and self.robots is None:
            raise ConfigError(
                "--fleet recombines the fleet from the robot states other shards publish: give it with --shard or "
                "--robots, or start a process with --fleet-only (without any of these the diagnoser diagnoses "
                "every robot and publishes the fleet itself)"
            )
        if self.shard is not None:
            i, n = self.shard
            if not (n >= 1 and 0 <= i < n):
                raise ConfigError(f"--shard {i}/{n}: expected 0 <= I < N")
        if self.robots is not None:
            validate_robot_glob(self.robots)
        object.__setattr__(self, "_owns", lru_cache(maxsize=_OWNERSHIP_CACHE)(self._decide))

    @classmethod
    def from_flags(cls, shard: str | None, robots: str | None, fleet: bool, fleet_only: bool) -> Role:
        """The role of ``--shard``, ``--robots``, ``--fleet`` and ``--fleet-only`` as given on the command line."""
        return cls(parse_shard(shard) if shard is not None else None, robots, fleet, fleet_only)

    # ------------------------------------------------------------ robots
    @property
    def everything(self) -> bool:
        """Every robot is this process's: the single-process default."""
        return self.shard is None and self.robots is None and not self.fleet_only

    @property
    def publishes_fleet(self) -> bool:
        return self.everything or self.fleet or self.fleet_only

    @property
    def recombines_published(self) -> bool:
        """The fleet is recombined from the robot states published on zenoh (by every owner)."""
        return self.fleet or self.fleet_only

    def _decide(self, robot: str) -> bool:
        if self.fleet_only:
            return False
        if self.shard is not None and shard_of(robot, self.shard[1]) != self.shard[0]:
            return False
        return self.robots is None or fnmatch.fnmatchcase(robot, self.robots)

    def owns(self, robot: str) -> bool:
        """Whether this process diagnoses ``robot`` (thread-safe: called on zenoh's threads too)."""
        return self._owns(robot)

    def owns_key(self, key: str) -> bool:
        """Whether the robot of ``qbfd/<robot>/...`` is this process's (a key of another shape: its second chunk)."""
        parts = key.split("/", 2)
        return len(parts) > 1 and self._owns(parts[1])

    # ------------------------------------------------------ subscriptions
    @property
    def _robot_chunk(self) -> str:
        """The robot chunk of the key expressions to subscribe to: as narrow as zenoh's wildcards can say the glob.

        A plain name is itself; ``*`` within a name is zenoh's ``$*`` (any characters within one chunk), so
        ``site1-*`` selects ``qbfd/site1-$*/...`` and the routers forward no other site's observations;
        a glob with ``?`` or ``[...]`` has no such form: every robot's (``*``), the glob decides on arrival.
        """
        glob = self.robots
        if glob is None or "?" in glob or "[" in glob:
            return "*"
        glob = re.sub(r"\*+", "*", glob)
        return "*" if glob == "*" else glob.replace("*", "$*")

    @property
    def observations(self) -> str:
        """What to subscribe to for observations (:attr:`_robot_chunk`)."""
        return f"{keys.PREFIX}/{self._robot_chunk}/*/obs"

    @property
    def agents(self) -> str:
        """Which agents' liveliness tokens to follow, likewise."""
        return f"{keys.PREFIX}/{self._robot_chunk}/agent"

    # ------------------------------------------------------------- words
    def describe(self) -> str:
        """The role in words, for the start-up log line."""
        if self.fleet_only:
            return "the fleet only, recombined from the robot states the shards publish"
        if self.everything:
            return "every robot and the fleet"
        parts = []
        if self.robots is not None:
            parts.append(f"robots matching {self.robots!r}")
        if self.shard is not None:
            i, n = self.shard
            parts.append(f"shard {i}/{n} (robots whose name's CRC-32 is {i} modulo {n})")
        fleet = "; and the fleet, recombined from the robot states every shard publishes" if self.fleet else ""
        return " among ".join(parts) + fleet

    def state_file_name(self, default: str) -> str | None:
        """The name of this role's state file (``default`` for every robot), None for the fleet only.

        Shards on one host share a state directory, so each keeps its own file.
        """
        if self.fleet_only:
            return None
        if self.everything:
            return default
        stem, dot, suffix = default.rpartition(".")
        name = stem
        if self.robots is not None:
            name += f"-robots-{quote(self.robots, safe='-_.')}"
        if self.shard is not None:
            name += f"-shard-{self.shard[0]}-of-{self.shard[1]}"
        return f"{name}{dot}{suffix}"


@dataclass
class _Heard:
    state: RobotState
    at: float  # when it arrived (monotonic s)


class PublishedStates:
    """The latest state of every robot as its owner published it, for the fleet's recombination.

    ``stale_after`` seconds without a new state make a robot STALE (its
    p_failure stays the last one's: its level says the number is old);
    ``forget_after`` seconds forget it (0: never), as the engine forgets
    components. An owner that forgets a robot deletes its state, which
    forgets it here at once.
    """

    def __init__(self, stale_after: float, forget_after: float) -> None:
        self.stale_after = stale_after
        self.forget_after = forget_after
        self._heard: dict[str, _Heard] = {}
        self._stale: set[str] = set()  # robots last reported as stale by current()

    def __len__(self) -> int:
        return len(self._heard)

    def put(self, state: RobotState, now: float) -> bool:
        """Keep ``state``; True when the fleet should be published again at once (a new robot, or another level or detection)."""
        old = self._heard.get(state.robot)
        self._heard[state.robot] = _Heard(state, now)
        return old is None or state.robot in self._stale or (old.state.level, old.state.detection) != (
            state.level, state.detection)

    def remove(self, robot: str) -> bool:
        """Forget ``robot`` (its owner deleted its state); True if it was known."""
        self._stale.discard(robot)
        return self._heard.pop(robot, None) is not None

    def current(self, now: float) -> list[RobotState]:
        """Every robot's state, sorted by name, those not heard of for ``stale_after`` s as STALE."""
        if self.forget_after:
            for robot in [r for r, h in self._heard.items() if now - h.at > self.forget_after]:
                self.remove(robot)
        out = []
        stale = set()
        for robot in sorted(self._heard):
            heard = self._heard[robot]
            age = now - heard.at
            if age > self.stale_after:
                stale.add(robot)
                out.append(heard.state.model_copy(update={
                    "level": "STALE", "message": f"its diagnoser has not published it for {age:.0f} s"}))
            else:
                out.append(heard.state)
        self._stale = stale
        return out
