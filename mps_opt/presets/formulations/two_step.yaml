# The paper's inference: smooth every agent of every candidate (f_M, f_G, f_L, f_A),
# freeze, score with f_O and f_C, draw j* from softmin(E / temperature).
name: two_step
solver: closed_form
dt: 0.1
threads: 2            # scoring threads (f_O beside f_C)
temperature: 1.0      # 0 picks the lowest energy
weights:
  motion: 1.0
  goal: 1.0
  linear_motion: 1.0
  velocity_change: 2.0
  obstacle: 1.0
  collision: 1.0
field:
  length_scale: 1.0   # sigma along the heading = length_scale * length / 2
  width_scale: 1.0    # sigma across = width_scale * width / 2
  cutoff: 3.0         # field is 0 beyond 3 sigma (Mahalanobis)
  road_edge_spacing: 0.5
  obstacle_neighbors: 8
  grid_cell: 1.0
  min_speed: 0.5      # heading held below this speed (m/s)
