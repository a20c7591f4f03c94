"""Monitoring: the surprise filter (filter), scores (score), alarm thresholds (threshold), the calibration of a
checkpoint (calibration), the online stream (stream) with its channel alignment (align), the mean-shift term
(shift), classical detectors (detectors) and fault-detection figures (detection)."""
