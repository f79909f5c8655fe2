# The "MTR+RAND" ablation: one of the J candidates uniformly at random per rollout, used
# as proposed (velocities by finite differences).
name: no_refinement
solver: closed_form   # unused (nothing is solved); kept so every preset names a solver
dt: 0.1
threads: 2            # scoring threads (f_O beside f_C)
weights:
  motion: 1.0
  goal: 1.0
  linear_motion: 1.0
  velocity_change: 2.0
  obstacle: 1.0
  collision: 1.0
field:
  length_scale: 1.0
  width_scale: 1.0
  cutoff: 3.0
  road_edge_spacing: 0.5
  obstacle_neighbors: 8
  grid_cell: 1.0
  min_speed: 0.5
score: false          # the uniform draw needs no energies; true computes them (diagnostics)
