"""The offline command lines: evaluate, calibrate, plan, sim_bag, convert."""
