"""Identification: residuals and Jacobians, the optimisers, uncertainty, multiple shooting, results, report."""
