# cvxpy with a choice of solver (cvxpy.installed_solvers()); DPP parameters, so re-solves
# skip re-canonicalization.
name: cvxpy
solver: CLARABEL
solver_options: {}
warm_start: true
threads: 1
