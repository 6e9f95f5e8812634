"""Lifelong learning: configs, the trainer, the run object and its evaluator, algorithms, results, metrics."""
