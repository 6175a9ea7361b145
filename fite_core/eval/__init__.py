"""Evaluation: the metrics and the paper's comparisons. See README.md in this folder."""
