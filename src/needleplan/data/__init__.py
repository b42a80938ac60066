"""Package data: the embedded default scenario (default.toml)."""
