"""gtfp.objectives."""
