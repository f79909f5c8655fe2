# The "MTR+RAND" ablation: one of the J candidates uniformly at random per rollout, used
# as proposed (velocities by finite differences).
# Shared settings (factor weights, fields, temperature, scoring threads) come from the
# one base, FormulationConfig in mps_opt/formulations/base.py (the paper's values);
# set any of them here to override, e.g.  weights: {collision: 2.0}
name: no_refinement
solver: closed_form   # unused (nothing is solved); kept so every preset names a solver
score: false          # the uniform draw needs no energies; true computes them (diagnostics)
