"""Excitation design (``coexos-id design``), one idea per module (each imports only those above it):

prior (a prior from the synthetic population when there is no cohort fit) -> candidates (the
building blocks: short trials the controller's passive mode runs) -> information (a trial's
predicted Fisher information from the fit's own Jacobian, the criteria) -> search (Fedorov exchange
under the time budget) -> run (``design_session``: the task check, the smoothness screen, the draws,
the search) -> report (design.json, report.md, the plots).
"""
