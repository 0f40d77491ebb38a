"""rndf_server."""
