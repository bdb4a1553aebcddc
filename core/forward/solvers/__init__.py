"""The QP solvers of the forward solve: the Riccati interior point, PIQP, IPOPT and the phase-1 LP."""
