"""gtfp.eval."""
