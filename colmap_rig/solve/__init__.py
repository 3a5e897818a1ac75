"""Levenberg–Marquardt with the points eliminated by the Schur complement."""
