"""Evaluation harness, statistics and the paper's experiments."""
