# Batched primal-dual interior point (Mehrotra) in numpy: all items of a QP batch at
# once, banded Cholesky of P + A'WA per item (constrained_qp: bandwidth 9). Items it
# does not finish (MAX_ITERATIONS / NUMERICAL_ERROR) are re-solved by the fallback.
name: batched_ipm
tol_feas: 1.0e-8
tol_gap_abs: 1.0e-10
tol_gap_rel: 1.0e-11
max_iter: 60
chunk: 1024
min_batch: 0
tail_items: 8       # the last <= 8 running items of a chunk after tail_after iterations go to
tail_after: 20      # the fallback (each pass over the band costs the same for 1 item or 1000)
threads: 1
max_bandwidth: 48
fallback: clarabel
retry_failed: true
on_max_iterations: fallback   # items at max_iter: re-solved by the fallback (counted), or "use": returned as is
regularization: 1.0e-12
refinement: 0      # iterative-refinement rounds per Newton solve (0: same answers, measured)
