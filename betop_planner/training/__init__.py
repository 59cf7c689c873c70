"""Training: losses (dataset, cache, trainer and checkpoints live beside them)."""

from __future__ import annotations
