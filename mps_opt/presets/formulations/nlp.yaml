# The whole factor graph of a candidate as one CasADi NLP (IPOPT), warm-started at the
# smoothed proposal; max over points -> log-mean-exp smooth maximum (tau below).
# Refines the best refine_top candidates after two_step scoring, then softmin among them.
name: nlp
solver: ipopt
smoother: closed_form
dt: 0.1
temperature: 1.0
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
refine_top: 1
smooth_max_temperature: 0.05
pair_buffer: 2.0       # m added to the reach of pairs / edge points chosen at the warm start
max_cpu_time: 10.0     # s per candidate
on_max_iterations: use  # a solve stopped by max_iter / max_cpu_time: its iterate is used, or "fallback"
