"""Calibration procedures (composing init, batch and intrinsics) and their result records."""
