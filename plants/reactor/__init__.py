"""The continuous stirred-tank reactor: physics (cstr), instruments (sensors), disturbances, faults, coolant
policies, batched simulation (simulate, batch_solver), campaign recording (campaign), its own forecast (forecast)
and a Gymnasium environment (gym_env)."""
