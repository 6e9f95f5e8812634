"""Lifelong learning: configs, the per-task trainer, single-task runs (and the protocol runner)."""
