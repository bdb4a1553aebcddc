"""The inverse job: learning (omega, rho) from observed trajectories by differentiating the equilibrium."""
