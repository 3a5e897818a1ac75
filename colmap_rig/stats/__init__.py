"""Residual statistics, covariances, outlier tests."""
