"""Figures of an evaluation (matplotlib, Agg backend, PNG), each written atomically.

- :func:`nmse_vs_horizon`: normalised MSE against horizon for every model and baseline, mean across held-out runs
  with a band from the 5 % to the 95 % quantile of the runs, one panel for all dimensions and one per channel,
  the Lab threshold dashed; it reads only the report (metrics.json), so the figure can be redrawn from the file.
- :func:`traces`: real against imagined trajectories for a few runs and dimensions: the context and what happened
  (black), the first world model's imagined median (of its samples before the observation noise) and the 5-95 %
  band of its predictive samples, the other models' and ARX's predictions.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after the backend choice
import numpy as np  # noqa: E402

from plants.files import write_atomic  # noqa: E402


def _save(fig, path: Path) -> None:
    """savefig to a temporary name in the same folder, then rename: a PNG with the final name is whole."""
    try:
        write_atomic(path, lambda p: fig.savefig(p, format="png", dpi=110, bbox_inches="tight"))
    finally:
        plt.close(fig)


def _curve(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def nmse_vs_horizon(report: dict, path: Path) -> None:
    """Normalised MSE (log scale) against horizon 1..H for every entry of ``report["models"]``: the mean over
    readings, then one panel per reading (at most 4 panels a row)."""
    from worldmodel.data.readings import short_name

    readings = list(report["data"]["readings"])
    panels = [("mean of readings", None)] + ([(short_name(r, readings), r) for r in readings]
                                             if len(readings) > 1 else [])
    cols = min(4, len(panels))
    rows = -(-len(panels) // cols)
    fig, grid = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False, constrained_layout=True)
    axes = grid.reshape(1, -1)
    for ax in axes[0][len(panels):]:
        ax.set_visible(False)
    H = report["config"]["horizon"]
    h = np.arange(1, H + 1)
    for ax, (title, reading) in zip(axes[0], panels):
        for name, entry in report["models"].items():
            spread = entry["nmse"] if reading is None else entry["readings"][reading]["nmse"]
            mean = _curve(spread["mean"])
            style = {"persistence": ":", "arx": "--"}.get(entry["kind"], "-")
            (line,) = ax.plot(h, mean, style, lw=1.6, label=name)
            ax.fill_between(h, _curve(spread["q05"]), _curve(spread["q95"]), color=line.get_color(), alpha=0.1,
                            lw=0)
        ax.axhline(report["config"]["lab_threshold"], color="grey", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel("horizon (steps after the context)")
        ax.set_title(title)
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("normalised MSE (1 = training mean)")
    axes[0][0].legend(fontsize=8)
    runs = report["data"]["runs_evaluated"]
    fig.suptitle(f"open-loop error after {report['config']['context']} context steps: mean over {runs} held-out "
                 f"runs, band 5-95 % of runs; dashed: Lab threshold", fontsize=10)
    _save(fig, path)


def default_dimensions(labels: list[str], most: int = 4) -> list[int]:
    """Dimension indices to draw: the first element of each field, up to ``most``."""
    picked, seen = [], set()
    for i, label in enumerate(labels):
        field = label.split("[")[0]
        if field not in seen:
            seen.add(field)
            picked.append(i)
    return picked[:most]


def traces(report: dict, arrays: dict, path: Path, runs: int = 3, dims: list[int] | None = None) -> None:
    """Real vs imagined for the middle window of each of the first ``runs`` held-out runs (rows) and the
    dimensions ``dims`` (columns; default :func:`default_dimensions`). Physical units, x in steps."""
    labels = report["data"]["dimensions"]
    dims = default_dimensions(labels) if dims is None else dims
    run_ids = list(dict.fromkeys(arrays["runs"].tolist()))[:runs]
    rows = []  # the middle window of each run
    for r in run_ids:
        idx = np.flatnonzero(arrays["runs"] == r)
        rows.append(int(idx[len(idx) // 2]))
    C, H = arrays["context_obs"].shape[1], arrays["truth"].shape[1]
    t_ctx, t_fut = np.arange(C), np.arange(C, C + H)
    main = arrays["main"]  # the first world model: its samples are drawn
    fig, axes = plt.subplots(len(rows), len(dims), figsize=(4.2 * len(dims), 2.8 * len(rows)), squeeze=False)
    others = [n for n in arrays["points"] if n not in ("persistence", main)]
    colours = {n: ("tab:orange" if n == arrays.get("arx") else f"C{2 + k}") for k, n in enumerate(others)}
    for r, w in enumerate(rows):
        for c, d in enumerate(dims):
            ax = axes[r][c]
            recorded = np.concatenate([arrays["context_obs"][w, :, d], arrays["truth"][w, :, d]])
            ax.plot(np.concatenate([t_ctx, t_fut]), recorded, color="black", lw=1.2, label="recorded")
            ax.axvline(C - 0.5, color="grey", lw=0.8, ls=":")
            smp = arrays["samples"].get(main)
            if smp is not None:  # the band of the predictive samples, the median of what the model imagined
                lo, hi = np.quantile(smp[:, w, :, d], [0.05, 0.95], axis=0)
                med = np.median(arrays.get("latent", {}).get(main, smp)[:, w, :, d], axis=0)
                ax.fill_between(t_fut, lo, hi, color="tab:blue", alpha=0.25, lw=0)
                ax.plot(t_fut, med, color="tab:blue", lw=1.4, label=f"{main}: imagined median, 5-95 %")
            else:
                ax.plot(t_fut, arrays["points"][main][w, :, d], color="tab:blue", lw=1.4, label=main)
            for name in others:
                ax.plot(t_fut, arrays["points"][name][w, :, d], ls="--" if name == arrays.get("arx") else "-",
                        color=colours[name], lw=1.0, label=name)
            if r == 0:
                ax.set_title(labels[d], fontsize=9)
            if c == 0:
                start = report["data"]["windows"][w]
                ax.set_ylabel(f"{Path(start['run']).name}\nstart {start['start']}", fontsize=8)
            if r == len(rows) - 1:
                ax.set_xlabel("step in window")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"recorded vs imagined: {C} context steps, then {H} steps open-loop under the recorded actions",
                 fontsize=10)
    _save(fig, path)
