# Batched primal-dual active set in numpy: all QPs of a call share P (dense P^-1 once per
# call), each item solves only its binding rows; every answer is checked on the KKT
# conditions, and items without a verified optimum are re-solved by the fallback.
name: active_set
max_iter: 25
tol_feas: 1.0e-9
tol_dual: 1.0e-9
regularization: 1.0e-12
max_entries: 4000000
max_rows: 4000
max_variables: 2000
fallback: clarabel
retry_failed: true
