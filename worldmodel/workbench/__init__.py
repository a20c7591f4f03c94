"""The workbench loop: ask the world model for the outcome of candidate experiments, and run the real plant only
where the model is unsure of its answer.

    start        the plant's present: C real readings o_0 .. o_{C-1} (a reference recording, or a short run
                 simulated here) and the true state x_{C-1}, from which every candidate experiment starts
    candidate    an open-loop coolant schedule a'_0 .. a'_{H-1} of the reactor's policy family (plants.reactor.policies),
                 run i of a campaign whose initial state is pinned to x_{C-1}: (seed, i) draws the schedule, the
                 feed disturbances and the sensor noise
    imagine      K trajectories per candidate (per checkpoint of an ensemble): filter the context (a posterior
                 sample at t = C-1 each), then roll the prior under the schedule: obs (K, H, O) for o'_1 .. o'_H
    uncertainty  u = mean over the H steps and O dimensions of the variance across the samples of obs / obs_std,
                 obs_std the training split's: the units of the normalised MSE (1.0 = the spread of the training
                 data). With several checkpoints the samples are pooled, so u holds their disagreement too.
    decide       u > threshold: run the real simulator (counted); else accept the imagined mean
    score        accepted candidates are simulated afterwards for scoring only (not counted); every candidate's
                 normalised MSE (imagined mean against the recorded readings) gives the accepted error and the
                 threshold's trade-off curve

``threshold=None`` calibrates it first, on ``calibration`` extra candidates of the same family (real runs,
counted) or on windows of held-out recordings that exist already (not counted): the largest calibration
uncertainty at which at most a share ``risk`` of the accepted calibration cases has a normalised MSE above
``tolerance``. Every real run goes through plants.reactor.recording's MCAP recording and is read back with
plants.recording, as a user's data would be.

- ``plant``: the plant's present (the start), the candidates' campaigns, their real runs
- ``loop``: imagine, decide, calibrate, score (:func:`explore`)
- ``report``: report.json, the trade-off, its figure, the text
"""

from .loop import (CALIBRATION_BASE, CANDIDATE_BASE, FAMILIES, OPEN_LOOP, WorkbenchConfig, calibrate_uncertainty,
                   explore, imagine, load_ensemble, nmse, plan_candidates, recorded_calibration, simulated_calibration,
                   summary, tradeoff, uncertainty)
from .plant import (Candidate, Start, candidate_campaign, candidate_initial_state, readings, recorded_truth,
                    simulate_candidates, simulated_start, start_from_recording)
from .report import explore_report, format_report, plot, prepare_output, write_outputs

__all__ = ["CALIBRATION_BASE", "CANDIDATE_BASE", "FAMILIES", "OPEN_LOOP", "Candidate", "Start", "WorkbenchConfig",
           "calibrate_uncertainty", "candidate_campaign", "candidate_initial_state", "explore", "explore_report",
           "format_report", "imagine", "load_ensemble", "nmse", "plan_candidates", "plot", "prepare_output",
           "readings", "recorded_calibration", "recorded_truth", "simulate_candidates", "simulated_calibration",
           "simulated_start", "start_from_recording", "summary", "tradeoff", "uncertainty", "write_outputs"]
