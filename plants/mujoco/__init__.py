"""Rigid-body plants: dm_control suite tasks and Gymnasium environments (plants), their exploration policies
(exploration), channels and file writing (recording), and scene geometry for viewers (scene)."""
