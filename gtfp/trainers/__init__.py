"""gtfp.trainers."""
