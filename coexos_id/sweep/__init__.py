"""Batch simulation: sweep configs, the plan and its chunked run, metrics, plots."""
