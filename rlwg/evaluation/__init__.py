"""Evaluation in the paper's regimes (section 4.4): rollouts, metrics, tables, figures and the report."""
