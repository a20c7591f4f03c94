"""Rigid-body plants: dm_control suite tasks and Gymnasium environments behind one interface (simulators), the
OpenGL backend chosen before dm_control loads (opengl), their exploration policies (exploration), episodes and
campaigns of them (plants), channels and file writing (recording), and scene geometry for viewers (scene)."""
