"""aegis: an experiment framework for almost-surely-safe offline RL (the AEGIS algorithm)."""

__version__ = "0.1.0"
