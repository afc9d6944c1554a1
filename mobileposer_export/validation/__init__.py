"""Judging artifacts: compare, goldens, evaluation against ground truth, budgets."""
