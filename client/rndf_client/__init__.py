"""rndf_client."""
