"""Rerun recordings: rollouts for inspection (rollout), counterfactuals (whatif), the .rrd writer (writer) and the
monitor's alarms in it (alarms), the only code that imports rerun."""
