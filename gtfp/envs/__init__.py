"""gtfp.envs."""
