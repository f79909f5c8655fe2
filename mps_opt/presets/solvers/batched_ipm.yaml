# Batched primal-dual interior point (Mehrotra), compiled: every item of a QP batch on
# its own, banded Cholesky of P + A'WA per item (constrained_qp: bandwidth 9). Items it
# does not finish (MAX_ITERATIONS / NUMERICAL_ERROR) are re-solved by the fallback.
name: batched_ipm
tol_feas: 1.0e-8
tol_gap_abs: 1.0e-10
tol_gap_rel: 1.0e-11
max_iter: 60
min_batch: 0
threads: 2          # items solved at once (numba threads; the machine has 2 cores)
max_bandwidth: 48
fallback: clarabel
retry_failed: true
on_max_iterations: fallback   # items at max_iter: re-solved by the fallback (counted), or "use": returned as is
regularization: 1.0e-12
refinement: 0      # iterative-refinement rounds per Newton solve (0: same answers, measured)
