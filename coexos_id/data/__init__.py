"""Logged experiments: dataset schema and validation, CSV import, alignment, trial files, synthetic cohorts."""
