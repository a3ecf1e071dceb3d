"""gtfp: game-theoretic joint forecasting and planning around people, on TorchRL."""
from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
