"""rndf."""
