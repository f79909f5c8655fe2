# OSQP 1.x through its own API: set up once per QP pattern, update vectors, warm start.
name: osqp
eps_abs: 1.0e-7
eps_rel: 1.0e-7
max_iter: 10000
polishing: false          # true prints a note per solve without active constraints
warm_starting: true
check_termination: 10       # pinned: OSQP's default costs speed
adaptive_rho_interval: 25   # pinned: the default (0, time based) is not reproducible
rho: 0.1
sigma: 1.0e-6
scaling: 10
time_limit: 0.0             # seconds per solve; 0 = none
threads: 1                  # OSQP releases the GIL: 2 pays on large QPs (scp)
