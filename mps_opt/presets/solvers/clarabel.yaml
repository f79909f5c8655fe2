# Clarabel (interior point) through its own API; in-place updates (presolve off).
name: clarabel
tol_gap_abs: 1.0e-9
tol_gap_rel: 1.0e-9
tol_feas: 1.0e-9
max_iter: 200
time_limit: 0.0
threads: 2
direct_solve_method: qdldl
