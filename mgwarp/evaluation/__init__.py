"""Closed-loop evaluation, ablations and result tables."""
