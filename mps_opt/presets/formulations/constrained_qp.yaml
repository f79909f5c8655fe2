# two_step's smoothing as a sparse QP with hard limits (speed / acceleration per agent
# type, keep-off-road-edge half-planes at the anchors), then f_O + f_C scoring and
# softmin. Only trajectories whose unconstrained optimum violates a limit are solved as
# QPs (the others are already optimal).
# Shared settings (factor weights, fields, temperature, scoring threads) come from the
# one base, FormulationConfig in mps_opt/formulations/base.py (the paper's values);
# set any of them here to override, e.g.  weights: {collision: 2.0}
name: constrained_qp
smoother: closed_form  # the unconstrained optimum that screens the QPs (run in float64)
solver: active_set   # compiled dual active set, every answer KKT-verified (clarabel re-solves the
                     # rest). Full runs (mps-opt bench simulate --rollouts 2, lane_graph, bundled
                     # scene, one process): active_set 29.5 s, piqp 40.0 s, batched_ipm 41.0 s
                     # (warm two_step 3.4 s); see experiments/results/benchmark_log.md
limits:
  enabled: true
  speed:          # m/s; null = no limit
    vehicle: 35.0
    pedestrian: 5.0
    cyclist: 15.0
    other: null
  acceleration:   # m/s^2
    vehicle: 6.0
    pedestrian: 3.0
    cyclist: 4.0
    other: null
  polygon_sides: 8   # |v| <= v_max as an inscribed polygon
road_edge:
  enabled: true
  margin: 0.2        # m beyond the box half width
  radius: 5.0        # only edges this close to an anchor constrain it
  agent_types: [vehicle]
  grid_cell: 1.0
screen: true         # QP only where the unconstrained optimum violates a limit
screen_families: true  # first only the violated row families (exact: re-solved with a dropped
                       # family added where it binds)
warm_duals: true     # a re-solve starts from its relaxation's row multipliers (active_set:
                     # at the relaxation's active set; the same optima)
tolerance: 1.0e-6
