"""Parameter blocks, residual blocks, losses, priors, gauge/datum."""
