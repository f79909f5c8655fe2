# two_step's per-agent smoothing, then one candidate chosen per agent (not one joint
# sample) on the pairwise factor graph: unary f_M, f_G, f_L, f_A, f_O and the proposal's
# prior, pairwise f_C between agents that can touch. BP + coordinate descent find the
# mode, Gibbs sweeps at the softmin temperature draw each rollout's choice near it.
# Shared settings (factor weights, fields, temperature, scoring threads) come from the
# one base, FormulationConfig in mps_opt/formulations/base.py (the paper's values);
# set any of them here to override, e.g.  weights: {collision: 2.0}
name: factorized
solver: closed_form
max_candidates: 24    # distinct candidates kept per agent (the most drawn)
prior_weight: 1.0     # weight of log(number of samples that drew the candidate)
iterations: 10        # BP iterations (0: none)
damping: 0.5          # message = damping * old + (1 - damping) * new
tolerance: 1.0e-3     # BP stops when no message moves more than this
icm_sweeps: 10        # coordinate-descent sweeps to a local minimum
sample_sweeps: 2      # Gibbs sweeps at `temperature` after ICM (0: the mode)
pair_radius: null     # m: pairs starting farther apart are not edges (null: exact pruning)
pair_steps: null      # f_C over the first steps only (null: the whole horizon)
