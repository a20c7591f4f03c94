"""The rigid-body plants: dm_control suite tasks and Gymnasium environments.

- ``opengl``: the OpenGL backend (``MUJOCO_GL``), chosen before dm_control loads
- ``simulators``: their environments behind one interface, the plant names
- ``exploration``: their action policies
- ``plants``: episodes and their campaigns
- ``recording``: their channels and file writing
- ``scene``: geometry, body poses, camera frames
"""
