"""Scoring: regions, metrics, priors, external models, figures and the report."""
