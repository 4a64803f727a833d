"""Evaluation: metrics, the polynomial baseline, batch evaluation over sets, its report and its figures."""
