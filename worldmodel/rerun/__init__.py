"""Rerun recordings: rollouts and counterfactuals for inspection (rollout) and the .rrd writer (writer), the only
code that imports rerun."""
