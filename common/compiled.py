"""The compiled DBN: the contract between model files and every filter.

A compiled model is plain numbers, so other tools can read it (format
``qbfd-compiled/1``)::

    {"format": "qbfd-compiled/1",
     "states": ["ok", "deadlock", ...],          # states[0] is failure-free
     "prior": [...],                              # belief before the first step
     "transition": [[...], ...],                  # T[i][j] = P(FT_t=j | FT_t-1=i)
     "observations": [{"name": "cpu", "edges": [...], "cpt": [[...], ...]}],
     "demand_quiet": {"cpu": [0, 1], "msg_rate": [0, 1]}}  # optional, see below

An observation with edges e_0 < ... < e_{K-2} has K bins: bin 0 is
(-inf, e_0), bin k is [e_{k-1}, e_k), the last is [e_{K-2}, +inf); a value on
an edge belongs to the upper bin. ``cpt[i][k] = P(bin k | FT = states[i])``.

``demand_quiet`` lists, per observation, the bins a demand-driven component
legitimately reads while it has no demand (:mod:`qbfd.common.evidence`): a
reading in one of them is left out of the evidence then.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_right
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from qbfd.common.errors import ModelError

FORMAT = "qbfd-compiled/1"

#: Rows of the prior, the transition and every CPT must sum to 1 within this.
ROW_SUM_TOLERANCE = 1e-6


@dataclass(frozen=True)
class CompiledObservation:
    """One observation node: its discretisation and its CPT.

    Attributes
    ----------
    name:
        Observation name, as in the evidence (``"cpu"``, ``"msg_rate"``, ...).
    edges:
        Strictly increasing bin edges, shape (K-1,).
    cpt:
        P(bin | root cause), shape (S, K); rows sum to 1.
    levels:
        Optional names of the K bins (``"zero"``, ``"normal"``, ...), for people.
    """

    name: str
    edges: np.ndarray
    cpt: np.ndarray
    levels: tuple[str, ...] = ()
    # the hot path bins one scalar at a time: bisect on a list beats numpy
    # there by an order of magnitude, and contiguous columns avoid a strided view
    _edge_list: list[float] = field(default_factory=list, compare=False, repr=False)
    _columns: tuple[np.ndarray, ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_edge_list", [float(e) for e in self.edges])
        object.__setattr__(self, "_columns", tuple(np.ascontiguousarray(c) for c in np.asarray(self.cpt).T))

    @property
    def n_bins(self) -> int:
        return int(self.cpt.shape[1])

    def bin(self, value: float) -> int:
        """Index of the bin holding ``value`` (a value on an edge goes up)."""
        return bisect_right(self._edge_list, value)

    def likelihood(self, value: float) -> np.ndarray:
        """P(bin(value) | each state), shape (S,): the CPT column of the value's bin."""
        return self._columns[bisect_right(self._edge_list, value)]

    def bins(self, values: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`bin`."""
        return np.searchsorted(self.edges, values, side="right")

    def bin_width(self, k: int) -> float:
        """Width of bin ``k``; an unbounded outer bin takes its inner neighbour's.

        Used by the disturbance model of the evaluation. A model with a
        single edge (two unbounded bins) has no finite width: 1.0 is used.
        """
        e = self.edges
        if len(e) < 2:
            return 1.0
        if k == 0:
            return float(e[1] - e[0])
        if k >= len(e):
            return float(e[-1] - e[-2])
        return float(e[k] - e[k - 1])


@dataclass(frozen=True)
class CompiledModel:
    """A DBN of section III of the paper, ready to filter.

    Attributes
    ----------
    states:
        Root-cause states; ``states[0]`` is the failure-free state (f_ok).
    prior:
        Belief before the first step, shape (S,).
    transition:
        ``transition[i, j] = P(FT_t = states[j] | FT_{t-1} = states[i])`` for
        one time slice, shape (S, S); the zero pattern of eq. (14).
    observations:
        The observation nodes, independent given the root cause (eq. 8, 9).
    name, slice_seconds:
        Bookkeeping: where it came from and the length of one time slice.
    """

    states: tuple[str, ...]
    prior: np.ndarray
    transition: np.ndarray
    observations: tuple[CompiledObservation, ...]
    name: str = ""
    slice_seconds: float = 1.0
    #: observation name -> bins that say nothing while a demand-driven component has no demand
    demand_quiet: dict[str, tuple[int, ...]] = field(default_factory=dict)
    _index: dict[str, int] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        self._index.update({o.name: i for i, o in enumerate(self.observations)})

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def ok_state(self) -> str:
        return self.states[0]

    @cached_property
    def observation_names(self) -> tuple[str, ...]:
        # asked for on every observation the diagnoser handles: built once
        return tuple(o.name for o in self.observations)

    def observation(self, name: str) -> CompiledObservation:
        return self.observations[self._index[name]]

    def observation_index(self, name: str) -> int | None:
        return self._index.get(name)

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "format": FORMAT,
            "name": self.name,
            "slice_seconds": self.slice_seconds,
            "states": list(self.states),
            "prior": self.prior.tolist(),
            "transition": self.transition.tolist(),
            "observations": [],
        }
        for o in self.observations:
            entry: dict[str, Any] = {"name": o.name, "edges": o.edges.tolist(), "cpt": o.cpt.tolist()}
            if o.levels:
                entry["levels"] = list(o.levels)
            out["observations"].append(entry)
        if self.demand_quiet:
            out["demand_quiet"] = {name: list(quiet) for name, quiet in self.demand_quiet.items()}
        return out

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<compiled>") -> "CompiledModel":
        """Validate and build; every problem found is reported at once."""
        return _parse_compiled(data, source)

    @classmethod
    def from_json_file(cls, path: str | Path) -> "CompiledModel":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise ModelError(str(path), [f"cannot read: {exc}"]) from None
        except json.JSONDecodeError as exc:
            raise ModelError(str(path), [f"not JSON: line {exc.lineno} column {exc.colno}: {exc.msg}"]) from None
        return cls.from_dict(data, str(path))


def _finite_matrix(value: Any, where: str, problems: list[str], ndim: int) -> np.ndarray | None:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        problems.append(f"{where}: not a {'vector' if ndim == 1 else 'matrix'} of numbers: {_short(value)}")
        return None
    if arr.ndim != ndim or arr.size == 0:
        problems.append(f"{where}: expected a non-empty {ndim}-d array of numbers, got {_short(value)}")
        return None
    if not np.all(np.isfinite(arr)):
        problems.append(f"{where}: contains NaN or inf")
        return None
    return arr


def _check_stochastic(arr: np.ndarray, where: str, problems: list[str]) -> None:
    rows = arr.reshape(-1, arr.shape[-1])
    if np.any(rows < 0):
        problems.append(f"{where}: negative probability {float(rows.min())}")
    for i, s in enumerate(rows.sum(axis=1)):
        if abs(s - 1.0) > ROW_SUM_TOLERANCE:
            label = where if arr.ndim == 1 else f"{where}[{i}]"
            problems.append(f"{label}: sums to {s:.9g}, not 1")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _parse_compiled(data: Any, source: str) -> CompiledModel:
    problems: list[str] = []
    if not isinstance(data, dict):
        raise ModelError(source, [f"top level: expected an object, got {type(data).__name__}"])
    if data.get("format") != FORMAT:
        problems.append(f"format: expected {FORMAT!r}, got {_short(data.get('format'))}")
    states = data.get("states")
    if not (isinstance(states, list) and states and all(isinstance(s, str) and s for s in states)):
        raise ModelError(source, problems + [f"states: expected a non-empty list of names, got {_short(states)}"])
    if len(set(states)) != len(states):
        problems.append(f"states: duplicate names in {states}")
    n = len(states)
    prior = _finite_matrix(data.get("prior"), "prior", problems, 1)
    if prior is not None:
        if prior.shape != (n,):
            problems.append(f"prior: expected {n} values (one per state), got {prior.shape[0]}")
        else:
            _check_stochastic(prior, "prior", problems)
    trans = _finite_matrix(data.get("transition"), "transition", problems, 2)
    if trans is not None:
        if trans.shape != (n, n):
            problems.append(f"transition: expected {n}x{n}, got {trans.shape[0]}x{trans.shape[1]}")
        else:
            _check_stochastic(trans, "transition", problems)
    obs_in = data.get("observations")
    observations: list[CompiledObservation] = []
    if not isinstance(obs_in, list):
        problems.append(f"observations: expected a list, got {_short(obs_in)}")
        obs_in = []
    seen: set[str] = set()
    for i, o in enumerate(obs_in):
        where = f"observations[{i}]"
        if not isinstance(o, dict):
            problems.append(f"{where}: expected an object, got {_short(o)}")
            continue
        name = o.get("name")
        if not isinstance(name, str) or not name:
            problems.append(f"{where}.name: expected a name, got {_short(name)}")
            continue
        where = f"observations[{i}] ({name})"
        if name in seen:
            problems.append(f"{where}: duplicate observation name")
        seen.add(name)
        unknown = set(o) - {"name", "edges", "cpt", "levels"}
        if unknown:
            problems.append(f"{where}: unknown keys {sorted(unknown)}")
        edges_raw = o.get("edges")
        if edges_raw == []:
            edges = np.zeros(0)
        else:
            edges = _finite_matrix(edges_raw, f"{where}.edges", problems, 1)
        cpt = _finite_matrix(o.get("cpt"), f"{where}.cpt", problems, 2)
        if edges is None or cpt is None:
            continue
        if np.any(np.diff(edges) <= 0):
            problems.append(f"{where}.edges: not strictly increasing: {edges.tolist()}")
        if cpt.shape != (n, len(edges) + 1):
            problems.append(
                f"{where}.cpt: expected {n}x{len(edges) + 1} (states x bins), got {cpt.shape[0]}x{cpt.shape[1]}"
            )
            continue
        _check_stochastic(cpt, f"{where}.cpt", problems)
        levels = o.get("levels", [])
        if levels and (not isinstance(levels, list) or len(levels) != cpt.shape[1]):
            problems.append(f"{where}.levels: expected {cpt.shape[1]} names, got {_short(levels)}")
            levels = []
        observations.append(CompiledObservation(name, edges, cpt, tuple(levels)))
    quiet_in = data.get("demand_quiet", {})
    demand_quiet: dict[str, tuple[int, ...]] = {}
    if not isinstance(quiet_in, dict):
        problems.append(f"demand_quiet: expected an object, got {_short(quiet_in)}")
        quiet_in = {}
    bins_of = {o.name: o.n_bins for o in observations}
    for name, quiet in quiet_in.items():
        if name not in bins_of:
            problems.append(f"demand_quiet.{name}: unknown observation {name!r} (known: {sorted(bins_of)})")
        elif not (isinstance(quiet, list) and all(type(k) is int and 0 <= k < bins_of[name] for k in quiet)):
            problems.append(
                f"demand_quiet.{name}: expected a list of bin indices below {bins_of[name]}, got {_short(quiet)}"
            )
        else:
            demand_quiet[name] = tuple(quiet)
    slice_seconds = data.get("slice_seconds", 1.0)
    if not isinstance(slice_seconds, (int, float)) or not math.isfinite(slice_seconds) or slice_seconds <= 0:
        problems.append(f"slice_seconds: expected a positive number, got {_short(slice_seconds)}")
        slice_seconds = 1.0
    if problems:
        raise ModelError(source, problems)
    assert prior is not None and trans is not None
    return CompiledModel(
        states=tuple(states),
        prior=prior,
        transition=trans,
        observations=tuple(observations),
        name=str(data.get("name", "")),
        slice_seconds=float(slice_seconds),
        demand_quiet=demand_quiet,
    )

