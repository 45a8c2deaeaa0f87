"""Evaluation: metrics, protocols, robustness sweeps, representation analysis and reports."""
