"""gtfp.modules."""
