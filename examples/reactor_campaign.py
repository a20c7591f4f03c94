"""Simulate a few reactor runs (one per fault kind), record them, read them back and plot what was recorded.

    python examples/reactor_campaign.py [--out recordings/example]

Writes one MCAP file per run and a PNG with temperature traces (fault onsets marked) and one run's spectrum over
time; prints where both went.
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from plants.reactor import campaign, faults, simulate  # noqa: E402
from plants.recording import read  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("recordings/example"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    kinds = list(faults.KINDS)
    fig, axes = plt.subplots(len(kinds) + 1, 1, figsize=(10, 2.2 * (len(kinds) + 1)), constrained_layout=True)
    for ax, kind in zip(axes, kinds):
        cfg = simulate.ReactorCampaign(steps=600, faults=(f"{kind}@25",), policy=simulate.policies.PolicyConfig("pi"))
        out = args.out / kind
        campaign.run_campaign(cfg, out, runs=1, seed=args.seed, overwrite=True)
        rec = read(out / "run-00000.mcap")
        t_min = rec.channel("/cstr/sensors").t_s / 60
        ax.plot(t_min, rec.channel("/cstr/sensors").data["T_K"], lw=0.8, label="T measured")
        ax.plot(t_min, rec.channel("/cstr/state").data["T_K"], lw=0.8, label="T true")
        ax.plot(t_min, rec.channel("/cstr/state").data["coolant_inlet_K"], lw=0.8, label="coolant inlet (applied)")
        for e in rec.events:
            ax.axvline(e["t_s"] / 60, color="red" if e["kind"] == "runaway" else "k", ls="--", lw=0.8)
        ax.set_title(f"{kind} (magnitude {rec.metadata['faults'][0]['magnitude']:.3g} "
                     f"{faults.KINDS[kind][0]}) at 25 min", fontsize=9)
        ax.set_ylabel("K")
    axes[0].legend(fontsize=7, ncol=3)
    spec = rec.channel("/cstr/spectrum")
    wl = np.array(spec.spec.extra_value("wavelengths_nm"))
    im = axes[-1].imshow(spec.data["absorbance"].T, aspect="auto", origin="lower",
                         extent=(0, t_min[-1], wl[0], wl[-1]), cmap="viridis")
    axes[-1].set_xlabel("time, min")
    axes[-1].set_ylabel("wavelength, nm")
    axes[-1].set_title(f"absorbance spectrum of the {kinds[-1]} run", fontsize=9)
    fig.colorbar(im, ax=axes[-1], label="AU")
    png = args.out / "reactor_campaign.png"
    fig.savefig(png, dpi=110)
    print(f"recordings in {args.out}/*/run-00000.mcap; plot in {png}")


if __name__ == "__main__":
    main()
