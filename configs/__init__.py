"""Shipped experiment files (installed as ``mgwarp.configs``); load them by name with ``mgwarp.config.load_experiment``."""

__all__ = []
