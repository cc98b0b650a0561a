"""The typed scenario: one TOML file, its dataclasses, parse and overrides (structure only; the channel checks its own tables)."""
