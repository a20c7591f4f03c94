"""Online fault monitoring with the world model, and the classical detectors it is compared with.

- ``filter``: the surprise filter
- ``score``: scores and alarms
- ``shift``: the residuals' mean-shift term
- ``threshold``: alarm thresholds from normal runs
- ``calibration``: the monitor's calibration, kept in the checkpoint
- ``stream``: one run through the online monitor
- ``align``: a followed recording's channels aligned into time steps
- ``detectors``: PCA, DPCA, residual detectors
- ``detection``: fault-scenario figures of merit
"""
