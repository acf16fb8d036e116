"""Figures of the evaluation, after the paper's Fig. 3, 5 and 6.

Reads the ``results.json`` written by :mod:`qbfd.sim.evaluation` (a plain dict), so
figures can be redrawn without re-running the grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

LABELS = {
    "qbfd": "QBFD (paper)",
    "qbfd_soft": "QBFD soft evidence",
    "fault_signature": "Fault-Signature",
    "mmae": "MMAE",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only; no display on a server
    import matplotlib.pyplot as plt

    return plt


def correctness_maps(results: dict, out: Path) -> list[Path]:
    """Fig. 3: per method, diagnosis and detection correctness over (mean factor, variance factor)."""
    plt = _plt()
    cfg = results["config"]
    mu, v = np.array(cfg["mean_factors"]), np.array(cfg["variance_factors"])
    paths = []
    for method, grids in results["grid"].items():
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
        for ax, task in zip(axes, ("diagnosis", "detection")):
            z = np.array(grids[task]).T  # rows: variance, columns: mean
            mesh = ax.pcolormesh(mu, v, z, vmin=0.5, vmax=1.0, shading="nearest", cmap="viridis")
            if z.shape[0] > 1 and z.shape[1] > 1:
                ax.contour(mu, v, z, levels=[0.9], colors="white", linewidths=1.5)
            ax.set_xlabel("mean factor μ")
            ax.set_ylabel("variance factor v")
            ax.set_title(f"{LABELS.get(method, method)}: {task}")
            fig.colorbar(mesh, ax=ax, label="correctness")
        path = out / f"fig3_{method}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def border_lines(results: dict, out: Path, level: float = 0.9) -> Path:
    """Fig. 5: the 90 % diagnosis-correctness border of every method in one plot."""
    plt = _plt()
    cfg = results["config"]
    mu, v = np.array(cfg["mean_factors"]), np.array(cfg["variance_factors"])
    fig, ax = plt.subplots(figsize=(6, 5.5), constrained_layout=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for colour, (method, grids) in zip(colours, results["grid"].items()):
        z = np.array(grids["diagnosis"]).T
        share = results["summary"][method]["share_cells_diagnosis_ge_90"]
        if z.shape[0] > 1 and z.shape[1] > 1 and z.min() < level <= z.max():
            ax.contour(mu, v, z, levels=[level], colors=[colour], linewidths=2)
        ax.plot([], [], color=colour, label=f"{LABELS.get(method, method)} ({share:.0%} of cells ≥ {level:.0%})")
    ax.set_xlabel("mean factor μ")
    ax.set_ylabel("variance factor v")
    ax.set_title(f"Border lines of {level:.0%} diagnosis correctness")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize=8)
    path = out / "fig5_border_lines.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def durations(results: dict, out: Path) -> Path | None:
    """Fig. 6: disturbance-free diagnosis correctness against the state duration."""
    series = results.get("durations") or {}
    if not series:
        return None
    plt = _plt()
    seconds = sorted(series, key=float)
    minutes = [float(s) / 60 for s in seconds]
    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    methods = list(series[seconds[0]])
    for method in methods:
        ax.plot(minutes, [series[s][method]["diagnosis"] for s in seconds], marker="o", label=LABELS.get(method, method))
    ax.set_xscale("log")
    ax.set_xticks(minutes, [f"{m:g}" for m in minutes])
    ax.set_xlabel("state duration (minutes)")
    ax.set_ylabel("diagnosis correctness")
    ax.set_title("Correctness against state duration (no disturbance)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    path = out / "fig6_state_duration.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Redraw the figures from a results.json: ``python -m qbfd.sim.figures RESULTS.json OUTDIR``."""
    import json
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m qbfd.sim.figures RESULTS.json OUTDIR", file=sys.stderr)
        return 2
    for path in write_figures(json.loads(Path(args[0]).read_text()), Path(args[1])):
        print(f"wrote {path}")
    return 0


def write_figures(results: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = correctness_maps(results, out)
    paths.append(border_lines(results, out))
    d = durations(results, out)
    if d is not None:
        paths.append(d)
    return paths


if __name__ == "__main__":
    raise SystemExit(main())
