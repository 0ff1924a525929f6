"""Identification, one idea per module (each imports only those above it):

config (the recipe, ``FitConfig``) -> residuals (the objective, bounds, Jacobians) -> problem (trials
prepared into a ``FitProblem``) -> optimize (the one Levenberg-Marquardt loop, the optax loop) ->
uncertainty (covariances, consider analysis, identifiability) and shooting (multiple shooting) ->
report, results (``FitResult``, params.json) -> run (``run_fit``: the stages of a fit).
"""
