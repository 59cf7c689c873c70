"""Evaluations that run planners over scenarios outside the closed loop: PDMScore and the
Test14-Inter-style mining built on it."""
