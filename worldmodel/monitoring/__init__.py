"""Monitoring: the surprise filter (filter), scores and calibration (score), the online stream (stream), the
mean-shift term (shift), classical detectors (detectors) and fault-detection figures (detection)."""
