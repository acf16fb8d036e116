"""``qbfd eval --workloads``: record the suite's traces, evaluate every method, write the results.

``DIR/traces/`` the recorded traces (replay traces with truth and phase),
``DIR/run/`` the programs' data and logs and the agents' logs,
``DIR/results.json``, ``DIR/results.md`` (the table) and, with matplotlib,
``DIR/workloads.png``.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

from qbfd.common.errors import ConfigError
from qbfd.sim.workloads import PROGRAMS, program_class
from qbfd.sim.workloads.base import FAILURES, HEALTHY_PHASES
from qbfd.sim.workloads.evaluate import METHODS, evaluate_traces
from qbfd.sim.workloads.record import record, schedule

#: (healthy minutes, healthy phase s, failure phase s, warm-up s) of each form
FULL = (30.0, 75.0, 30.0, 45.0)
QUICK = (2.5, 20.0, 20.0, 40.0)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def parse_programs(text: str | None) -> list[str]:
    """``--programs a,b``: known names, in the suite's order; all of them by default."""
    if not text:
        return list(PROGRAMS)
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in PROGRAMS]
    if unknown or not names:
        raise ConfigError(f"--programs {text!r}: unknown program {', '.join(unknown) or '(none)'}; "
                          f"choose from {', '.join(PROGRAMS)}")
    return [n for n in PROGRAMS if n in names]


def main_workloads(
    out: Path,
    *,
    programs: Sequence[str],
    quick: bool = False,
    healthy_minutes: float | None = None,
    phase_seconds: float | None = None,
    failure_seconds: float | None = None,
    methods: Sequence[str] | None = None,
    seed: int = 2014,
    traces_from: Path | None = None,
) -> int:
    """Record (unless ``traces_from``), evaluate and report; 0 on success."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if threading.current_thread() is threading.main_thread():
        # SIGTERM ends a run like Ctrl-C: every program and agent is stopped and reaped
        signal.signal(signal.SIGTERM, _interrupt)
    methods = list(methods or METHODS)
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    summary: dict[str, Any] = {}
    if traces_from is None:
        form = QUICK if quick else FULL
        minutes = form[0] if healthy_minutes is None else healthy_minutes
        phase_s = form[1] if phase_seconds is None else phase_seconds
        failure_s = form[2] if failure_seconds is None else failure_seconds
        classes = [program_class(n) for n in programs]
        schedules = {
            cls.name: schedule(cls.failures, healthy_seconds=minutes * 60.0, seed=seed + i, phase_seconds=phase_s,
                               failure_seconds=failure_s, warmup_seconds=form[3])
            for i, cls in enumerate(classes)
        }
        summary = record(classes, out, schedules, seed=seed)
        if summary["errors"]:
            print("\n".join(f"qbfd eval: {e}" for e in summary["errors"]), file=sys.stderr)
        traces = {n: out / "traces" / f"{n}.jsonl" for n in programs}
    else:
        traces = {n: traces_from / f"{n}.jsonl" for n in programs}
        missing = [str(p) for p in traces.values() if not p.exists()]
        if missing:
            raise ConfigError(f"--traces-from {traces_from}: no trace {', '.join(missing)}")
    results = evaluate_traces(traces, methods)
    document = {
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "seconds": time.time() - started,
        "methods": methods,
        "programs": {
            n: {"kind": program_class(n).kind, "failures": list(program_class(n).failures), "how": program_class(n).how}
            for n in programs
        },
        "recording": {n: {k: v for k, v in info.items() if k != "phases"} for n, info in summary.get("programs", {}).items()},
        "results": results,
    }
    (out / "results.json").write_text(json.dumps(document, indent=1) + "\n")
    table = markdown_table(results) + "\n" + phase_table(results)
    (out / "results.md").write_text(table)
    print(table)
    figure = draw_figure(results, out / "workloads.png")
    print(f"results in {out / 'results.json'}" + (f", figure {figure}" if figure else " (no matplotlib: no figure)"))
    return 1 if summary.get("errors") else 0


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None, fmt: str = "{:.1f}") -> str:
    return "—" if x is None else fmt.format(x)


def markdown_table(results: dict[str, Any]) -> str:
    """One row per program and method."""
    rows = [
        "| program | method | healthy min | false ERROR episodes (/h) | healthy not OK | failures diagnosed "
        "| median time to diagnosis | correctness |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for program, by_method in results.items():
        for method, r in by_method.items():
            rows.append(
                f"| {program} | {method} | {r['healthy_seconds'] / 60:.1f} | {r['false_error_episodes']} "
                f"({_num(r['false_error_episodes_per_hour'])}) | {_pct(r['healthy_not_ok'])} "
                f"| {r['failures_diagnosed']} of {len(r['failures'])} "
                f"| {_num(r['median_time_to_diagnosis'], '{:.1f} s')} | {_pct(r['correctness'])} |"
            )
    return "\n".join(rows) + "\n"


def phase_table(results: dict[str, Any]) -> str:
    """Per program and phase: the share of slices not OK (healthy) or not diagnosed right (failures)."""
    methods = list(next(iter(results.values()))) if results else []
    rows = [
        "| program | phase | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for program, by_method in results.items():
        phases = sorted({ph for r in by_method.values() for ph in r["per_phase"]}, key=_phase_order)
        for phase in phases:
            cells = []
            for method in methods:
                row = by_method[method]["per_phase"].get(phase)
                if row is None:
                    cells.append("—")
                elif phase in FAILURES:
                    cells.append(f"{100 * (1 - row['correctness']):.0f} % wrong")
                else:
                    cells.append(f"{100 * row['not_ok_share']:.0f} % not OK")
            rows.append(f"| {program} | {phase} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def _phase_order(phase: str) -> int:
    order = ["warmup", *HEALTHY_PHASES, *FAILURES]
    return order.index(phase) if phase in order else len(order)


def draw_figure(results: dict[str, Any], path: Path) -> Path | None:
    """Healthy time not OK and correctness per program and method; None without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    programs = list(results)
    methods = list(next(iter(results.values()))) if results else []
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    width = 0.8 / max(1, len(methods))
    panels = (
        ("healthy time not OK (%)", lambda r: 100 * (r["healthy_not_ok"] or 0)),
        ("false ERROR episodes per hour", lambda r: r["false_error_episodes_per_hour"] or 0),
        ("correctness (%)", lambda r: 100 * (r["correctness"] or 0)),
    )
    for ax, (title, value) in zip(axes, panels):
        for j, method in enumerate(methods):
            xs = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(programs))]
            ax.bar(xs, [value(results[p][method]) for p in programs], width, label=method)
        ax.set_xticks(range(len(programs)), programs)
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
