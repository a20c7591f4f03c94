"""The continuous stirred-tank reactor.

- ``cstr``: the reactor's equations, parameters, steady states
- ``sensors``: instruments: temperatures, pressure, flows, the spectrum
- ``disturbances``: feed random walks, mixing bursts, catalyst deactivation
- ``faults``: fault kinds, schedules, their effect
- ``policies``: coolant policies, the PI controller
- ``simulate``: batched runs: plan, integrate, sample
- ``batch_solver``: the vectorised Dormand-Prince integrator, a step size per run
- ``recording``: the reactor's channels and run metadata, one run to one file
- ``campaign``: a campaign of runs over the worker pool (``plants.pool``), one MCAP file each
- ``forecast``: the physics forecast from a recorded state
- ``gym_env``: the Gymnasium environment ``plants/CSTR-v0``
"""
