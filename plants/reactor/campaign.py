"""Reactor campaigns: simulate many runs in worker processes and record each to its own MCAP file.

Run ``i`` of a campaign is written to ``run-{i:05d}.mcap`` (:mod:`plants.recording` layout, reactor channels by
:mod:`plants.reactor.recording`). Runs are simulated in chunks (vectorised), chunks are spread over worker processes,
and ``shard=(i, n)`` keeps only the runs whose index is i modulo n (:mod:`plants.pool`). Every run depends only on
(seed, index): the files' arrays are identical whatever the worker count, chunking or sharding. The output folder
is held while the campaign writes there, and an interrupted campaign is completed with ``resume``
(:mod:`plants.campaign_files`).
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path

from plants.campaign_files import campaign_output
from plants.pool import check_stop, chunks, run_chunks, run_path, shard_indices
from .recording import PLANT, config_dict, plan_metadata, write_run
from .simulate import ReactorCampaign, plan, simulate


def _simulate_and_write(cfg: ReactorCampaign, seed: int, runs: int, indices: list[int], out_dir: str,
                        pace_s: float | None = None, overwrite: bool = True) -> list[dict]:
    summaries = []
    check_stop()
    for run in simulate(cfg, seed, indices, poll=check_stop):
        check_stop()
        write_run(cfg, run, run_path(Path(out_dir), run.plan.index), seed, runs, pace_s, overwrite=overwrite)
        summaries.append({"index": run.plan.index, "policy": run.plan.policy,
                          "faults": [f.kind for f in run.plan.faults],
                          "runaway": any(e["kind"] == "runaway" for e in run.events),
                          "T_max_K": float(run.state["T_K"].max())})
    return summaries


def run_campaign(cfg: ReactorCampaign, out_dir: str | os.PathLike, runs: int, seed: int, workers: int = 1,
                 shard: tuple[int, int] = (0, 1), overwrite: bool = False, progress=None,
                 chunk: int | None = None, pace_s: float | None = None, resume: bool = False) -> list[dict]:
    """Simulate and record runs ``shard_indices(runs, shard)`` into ``out_dir``; returns one summary per run
    simulated (with ``resume``, the runs that were missing).

    progress: optional callable(n_runs_done). Refuses to replace existing recordings unless ``overwrite``; with
    ``resume``, keeps the runs of this campaign already there and simulates the others. Refuses a folder another
    writer holds (plants.lock.FolderInUse). pace_s: record live, one sample every pace_s seconds (``write_run``),
    one run after the other in this process.
    """
    indices = shard_indices(runs, shard)
    campaign = {"plant": PLANT, "seed": seed, "campaign_runs": runs, "config": config_dict(cfg)}
    expected = partial(_expected, cfg, seed, runs)
    with campaign_output(out_dir, indices, runs, campaign=campaign, expected=expected, overwrite=overwrite,
                         resume=resume, shard=shard, progress=progress) as (out, todo):
        work = partial(_simulate_and_write, cfg, seed, runs, out_dir=str(out), pace_s=pace_s, overwrite=overwrite)
        if pace_s is not None:
            workers, chunk = 1, 1
        return run_chunks(work, chunks(todo, workers, chunk), workers, progress) if todo else []


def _expected(cfg: ReactorCampaign, seed: int, runs: int, index: int) -> dict:
    return plan_metadata(cfg, plan(cfg, seed, index), seed, runs, provenance=False)
