"""Hydra config group of the training pipeline (``training/default.yaml``)."""
