"""The continuous stirred-tank reactor: physics (cstr), instruments (sensors), disturbances, faults, coolant
policies, batched simulation (simulate, batch_solver), one run's MCAP channels, metadata and file (recording),
campaigns of many runs over worker processes (campaign), its own forecast (forecast) and a Gymnasium environment
(gym_env)."""
