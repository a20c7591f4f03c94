"""The fault-detection study: how the monitor compares with classical detectors on reactor fault scenarios (used by
``examples/fault_detection.py`` and ``examples/parameter_reference.py``, never by ``worldmodel monitor``).

- ``detection``: the minute-based figures of merit on reactor scenarios (FDR, FAR, delay), the detectability
  bound from fault-free twins, the comparison table and its targets
- ``detectors``: the classical detectors: PCA, DPCA, ARX residuals
- ``ekf``: an extended Kalman filter on the reactor's equations, the model-based anchor of the study
- ``tradeoff``: the false-alarm / detection trade-off curve (ARL) of every detector, its targets
"""
