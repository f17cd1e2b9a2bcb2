"""lapla: the reproducible pipeline for LaPla, a latent-aligned VLA driving planner."""

__version__ = "0.1.0"
