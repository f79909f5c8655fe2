# PIQP (proximal interior point) through its own sparse API; set up once per bound
# pattern, in-place updates per item (no warm start: an interior point; no threads:
# PIQP holds the GIL while solving).
name: piqp
eps_abs: 1.0e-9
eps_rel: 1.0e-10
eps_duality_gap_abs: 1.0e-9
eps_duality_gap_rel: 1.0e-10
max_iter: 250
kkt_solver: sparse_multistage
preconditioner_iter: 10
preconditioner_reuse_on_update: true
