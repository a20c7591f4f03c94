"""Fresh fault-free runs of a plant, simulated from a recording's metadata, for the monitor to calibrate on.

A reactor recording (plant "cstr") keeps its whole campaign in its metadata (``config``, which
``plants.reactor.recording.config_from_dict`` turns back into the campaign, as ``worldmodel simulate --resume``
checks it): the same campaign with its faults off (the same plant parameters, policy mix, disturbances, sensors
and run length) is simulated under a new seed, ``SEED_OFFSET`` + the recording's seed, which no campaign of the
repository's tools uses, so the runs are neither the training runs nor the held-out ones. Other plants
(dm_control, Gymnasium, foreign files) are not re-simulated from their metadata: they need held-out normal
recordings (``--calibration-data``).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

SEED_OFFSET = 2 ** 32
"""Calibration campaigns' seed: the recording's campaign seed plus this."""


def why_not(metadata: dict | None) -> str:
    """"" where a recording with ``metadata`` can be re-simulated; else why not (one phrase)."""
    from plants.reactor.recording import PLANT

    plant = (metadata or {}).get("plant")
    if plant != PLANT or not isinstance(metadata.get("config"), dict):
        return (f"its plant ({plant or 'unknown'}) cannot be re-simulated from its metadata (only reactor "
                f"recordings can)")
    return ""


def campaign(metadata: dict):
    """The recording's campaign (``plants.reactor.simulate.ReactorCampaign``) with its faults off."""
    from plants.reactor.recording import config_from_dict

    return dataclasses.replace(config_from_dict(metadata["config"]), faults=(), fault_probability=0.0)


def runs_for(metadata: dict, hours: float, warmup: int = 0) -> int:
    """Runs of the recording's length that hold at least ``hours`` hours of operation after their warm-up."""
    cfg = campaign(metadata)
    per_run = max(cfg.steps - warmup, 0) * cfg.sample_period_min / 60.0
    if per_run <= 0:
        raise ValueError(f"the recording's runs ({cfg.steps} steps) are no longer than the warm-up ({warmup})")
    return max(1, math.ceil(hours / per_run - 1e-9))


def simulate_normal(metadata: dict, hours: float, out_dir: Path, workers: int = 1, progress=None,
                    warmup: int = 0) -> list[Path]:
    """Simulate ``runs_for(metadata, hours, warmup)`` fault-free runs of the recording's campaign into
    ``out_dir`` (a new or empty folder); returns their paths."""
    from plants.reactor.campaign import run_campaign

    cfg, runs = campaign(metadata), runs_for(metadata, hours, warmup)
    seed = int(metadata.get("seed", 0)) + SEED_OFFSET
    run_campaign(cfg, out_dir, runs, seed, workers=workers, progress=progress)
    return sorted(Path(out_dir).glob("run-*.mcap"))
