"""Seeded synthetic blocks with ground truth (Maltese cross, forward-moving rig, generic rigs)."""
