"""rndf_training."""
