"""gtfp.data."""
