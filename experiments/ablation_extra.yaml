# The rest of the ablation, on the same 13 real scenes as ablation.yaml, with their own
# baselines: constrained_qp by two QP backends that reach the same optima (the compiled
# active set and Clarabel) and with noisy constant-velocity proposals, and the joint
# formulations with those proposals. The cells named as in ablation.yaml are the same
# experiments (tests/experiments/test_grid.py checks it) and give the same rows.
#
#   mps-opt sweep experiments/ablation_extra.yaml --out runs/ablation_extra
#
# Cost: constrained_qp with Clarabel and nlp are the slow cells (RESULTS.md Table 2 gives
# each cell's seconds per scene). batched_ipm, 4x Clarabel's time on the small scenes, is
# left out (tests/solvers checks its agreement); with noisy constant-velocity proposals
# nearly every trajectory is distinct and breaks a limit, so the active set costs more
# than with lane-graph proposals. OSQP reaches the same optimum about 6x slower than
# Clarabel (`mps-opt bench solvers`) and is left out. Same settings as ablation.yaml:
# 32 rollouts x 80 steps, J = 60, horizon 80, replanning every 10 steps.
# To fit a small machine, pass a subset: --scenarios FILE ... and/or --cells NAME ...
name: ablation_extra
scenarios:
  - ${shared}/data/womd/tfrecord
  - ${shared}/data/womd/json
metrics_config: "2024"
base:
  sim:
    rollouts: 32
    candidates: 60
    horizon: 80
    steps: 80
    replan_every: 10
    seed: 0
    ego_policy: joint
cells:
  # --- lane-graph proposals ---
  - name: no_refinement-lane_graph
    formulation: no_refinement
    proposal: lane_graph
    set: {formulation.score: false}
  - name: two_step-closed_form-lane_graph
    formulation: two_step
    solver: closed_form
    proposal: lane_graph
  - name: constrained_qp-clarabel-lane_graph
    formulation: constrained_qp
    solver: clarabel
    proposal: lane_graph
  - name: constrained_qp-active_set-lane_graph
    formulation: constrained_qp
    solver: active_set
    proposal: lane_graph
  # --- noisy constant-velocity proposals ---
  - name: no_refinement-constant_velocity
    formulation: no_refinement
    proposal: constant_velocity
    set: {formulation.score: false, proposal.options.speed_noise: 1.0,
          proposal.options.heading_noise: 0.1}
  - name: two_step-closed_form-constant_velocity
    formulation: two_step
    solver: closed_form
    proposal: constant_velocity
    set: {proposal.options.speed_noise: 1.0, proposal.options.heading_noise: 0.1}
  - name: constrained_qp-active_set-constant_velocity
    formulation: constrained_qp
    solver: active_set
    proposal: constant_velocity
    set: {proposal.options.speed_noise: 1.0, proposal.options.heading_noise: 0.1}
  - name: scp-constant_velocity
    formulation: scp
    proposal: constant_velocity
    set: {proposal.options.speed_noise: 1.0, proposal.options.heading_noise: 0.1}
  - name: nlp-ipopt-constant_velocity
    formulation: nlp
    solver: ipopt
    proposal: constant_velocity
    set: {proposal.options.speed_noise: 1.0, proposal.options.heading_noise: 0.1}
