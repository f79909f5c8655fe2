# Batched dual active set (Goldfarb-Idnani), compiled: all QPs of a call share P (its
# banded Cholesky factor once per call), each item pays only for its binding rows; every
# answer is checked on the KKT conditions, and items without a verified optimum are
# re-solved by the fallback.
name: active_set
max_iter: 1000
max_active: 320
tol_feas: 1.0e-9
tol_dual: 1.0e-9
dependence: 1.0e-10
max_bandwidth: 64
threads: 2          # items solved at once (numba threads; the machine has 2 cores)
fallback: clarabel
retry_failed: true
