"""Rerun recordings (.rrd); ``writer`` and ``alarms`` are the only code that imports rerun.

- ``rollout``: forecasts and KL of whole runs
- ``whatif``: counterfactuals: fork a run's state, imagine other actions
- ``writer``: the .rrd file: entities, timelines, blueprint
- ``alarms``: the monitor's alarms in a .rrd
"""
