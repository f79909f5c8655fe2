# The paper's inference: smooth every agent of every candidate (f_M, f_G, f_L, f_A),
# freeze, score with f_O and f_C, draw j* from softmin(E / temperature).
# Shared settings (factor weights, fields, temperature, scoring threads) come from the
# one base, FormulationConfig in mps_opt/formulations/base.py (the paper's values);
# set any of them here to override, e.g.  weights: {collision: 2.0}
name: two_step
solver: closed_form
