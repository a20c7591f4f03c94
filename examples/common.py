"""What the example scripts share: the worldmodel commands run in this process, and the overlay plots.

Every step goes through the same subcommands a user types (``worldmodel simulate``, ``train``, ``evaluate``), so
the examples exercise exactly the documented interface; results come back from the files those commands write.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from plants.recording import RecordingError, read  # noqa: E402
from plants.files import write_atomic  # noqa: E402
from worldmodel.cli import main as worldmodel  # noqa: E402


def run(*argv) -> None:
    """``worldmodel ARGV...``; a failing command ends the script with its exit code."""
    argv = [str(a) for a in argv]
    print("$ worldmodel " + " ".join(argv), flush=True)
    code = worldmodel(argv)
    if code:
        sys.exit(code)


def simulate(plant: str, out: Path, runs: int, steps: int, seed: int, *extra) -> Path:
    """Record a campaign into ``out`` unless a complete one of this plant, seed, run count and length is already
    there (recorded in a format this version reads)."""
    if not _recorded(out, plant, runs, steps, seed):
        run("simulate", plant, "--runs", runs, "--steps", steps, "--seed", seed, "--out", out, "--overwrite",
            "--workers", min(2, os.cpu_count() or 1), "--quiet", *extra)
    return out


def _recorded(out: Path, plant: str, runs: int, steps: int, seed: int) -> bool:
    files = sorted(out.glob("run-*.mcap"))
    if len(files) != runs:
        return False
    try:
        meta = read(files[0], topics=[]).metadata
    except RecordingError:  # an older format version, or a damaged file: record again
        return False
    return (meta.get("plant"), meta.get("seed"), meta.get("steps_requested", meta.get("steps"))) == (plant, seed, steps)


def train(data: Path, out: Path, steps: int, seed: int, *flags, again: bool = False) -> Path:
    """Train into ``out``; a finished run of the same command is kept unless ``again``. Returns the run folder."""
    argv = [str(a) for a in ("train", data, "--out", out, "--steps", steps, "--seed", seed, "--quiet", *flags)]
    stamp = out / "example-command.json"
    if again or not stamp.exists() or json.loads(stamp.read_text()) != argv:
        if out.exists():
            for f in out.iterdir():
                f.unlink()
        run(*argv)
        stamp.write_text(json.dumps(argv))
    return out


def evaluate(main: tuple[str, Path], data: Path, out: Path, *flags, compare: dict[str, Path] | None = None) -> dict:
    """``worldmodel evaluate NAME=RUN DATA --compare ...``; returns metrics.json."""
    name, path = main
    others = [f"{n}={p}" for n, p in (compare or {}).items()]
    run("evaluate", f"{name}={path}", data, "--out", out, "--overwrite", "--quiet", *flags,
        *(["--compare", *others] if others else []))
    return json.loads((out / "metrics.json").read_text())


def curves(run_dir: Path, key: str) -> tuple[list[int], list[float]]:
    """(step, value) of ``key`` in a run's metrics.jsonl training records."""
    xs, ys = [], []
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if key in r and not r.get("validation"):
            xs.append(r["step"])
            ys.append(r[key])
    return xs, ys


def nmse_overlay(report: dict, path: Path, title: str, names: list[str] | None = None) -> None:
    """Mean normalised MSE vs horizon of the report's models, with the 25-75 % band across runs."""
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    for name, m in report["models"].items():
        if names is not None and name not in names:
            continue
        mean = m["nmse"]["mean"]
        h = range(1, len(mean) + 1)
        line, = ax.plot(h, mean, ls="--" if m.get("kind") == "physics" else "-",
                        label=f"{name} (Lab horizon {m['lab_horizon'] or '> ' + str(len(mean))})")
        ax.fill_between(h, m["nmse"]["q25"], m["nmse"]["q75"], color=line.get_color(), alpha=0.15)
    ax.axhline(report["config"]["lab_threshold"], color="k", ls=":", lw=0.8, label="Lab threshold")
    ax.set_yscale("log")
    ax.set_xlabel("horizon (steps after the context)")
    ax.set_ylabel("normalised MSE")
    ax.set_title(title)
    ax.legend(fontsize=8)
    save(fig, path)


def save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_atomic(path, lambda p: fig.savefig(p, dpi=120))
    finally:
        plt.close(fig)


def table(report: dict, horizons=(1, 5, 10, 20, 40, 50)) -> str:
    """A plain-text table: normalised MSE at a few horizons and the Lab horizon of every model."""
    H = report["config"]["horizon"]
    hs = [h for h in horizons if h <= H]
    w = max([22] + [len(name) + 2 for name in report["models"]])
    lines = [f"{'model':<{w}}" + "".join(f"{'h' + str(h):>9}" for h in hs) + f"{'Lab h':>8}"]
    for name, m in report["models"].items():
        mean = m["nmse"]["mean"]
        cells = "".join(f"{mean[h - 1]:>9.4f}" if mean[h - 1] is not None else f"{'-':>9}" for h in hs)
        lines.append(f"{name:<{w}}{cells}{str(m['lab_horizon'] or '>' + str(H)):>8}")
    return "\n".join(lines)
