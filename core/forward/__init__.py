"""The forward job: a game's equilibrium, or the certificate that none exists."""
