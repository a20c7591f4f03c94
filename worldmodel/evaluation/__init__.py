"""Evaluation: open-loop prediction on held-out runs (openloop), baselines, metrics, the report (evaluate) and its
plots."""
