"""Command-line layer (the only place Hydra is imported)."""
