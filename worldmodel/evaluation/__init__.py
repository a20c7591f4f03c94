"""Evaluation: open-loop prediction on held-out runs against baselines.

- ``openloop``: observe C, imagine H, compare
- ``baselines``: persistence, ARX
- ``metrics``: normalised MSE, coverage, CRPS
- ``scoring``: one predictor's entry in the report: errors per horizon, calibration
- ``evaluate``: the report (metrics.json)
- ``plots``: its figures
"""
