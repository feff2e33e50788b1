"""MPC baselines: the CasADi trajectory-optimisation teacher (on the Pinocchio model with the
calibrated contact model), the MuJoCo shooting teacher that polishes and checks its labels,
and the MPC policies built on them (the command projection lives in `snakeop.control`)."""
