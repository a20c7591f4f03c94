"""Online fault monitoring with the world model, and the classical detectors it is compared with.

- ``filter``: the surprise filter
- ``score``: scores, their calibration on normal runs
- ``attribution``: an alarm episode's record and the readings that raised it
- ``shift``: the residuals' mean-shift term
- ``innovation``: the normalised one-step innovations' CUSUM per reading
- ``parity``: the relations between readings at an instant, and their residuals
- ``tail``: thresholds for rare alarms from the tail of each statistic's hourly maxima
- ``robust``: robust centre and scale
- ``threshold``: alarm thresholds from normal runs
- ``episodes``: alarm episodes, their rate per day of normal operation, calibration to a target rate
- ``batch``: the filter's traces of many runs at once (calibration)
- ``normal_runs``: fresh fault-free runs simulated from a recording's metadata (calibration)
- ``clock``: the recording's own clock (seconds; the reactor's minutes beside)
- ``calibration``: the monitor's calibration, kept in the checkpoint
- ``online``: the online scorer: one run's steps scored as they come, the history kept for the alarms
- ``stream``: one run through the online monitor
- ``follow_segments``: a foreign file followed as it grows, each segment one run
- ``runs``: every recording of a ``monitor`` call through the monitor, one after the other
- ``align``: a followed recording's channels aligned into time steps
- ``outcomes``: each monitored run's alarms judged against its recorded fault (alarms.json's scoring)
- ``report``: alarms.json, rewritten as the runs go and completed with their scoring
- ``study``: the fault-detection study: classical detectors, scenario figures of merit, the trade-off curve
"""
