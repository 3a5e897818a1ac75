"""Camera models as chains of modules that return their own Jacobians (DBAT)."""
