# The rest of the ablation, on the six smallest real scenes (GPUDrive JSON, 9-16 sim
# agents), with their own baselines: constrained_qp by two QP backends that reach the
# same optima (the compiled active set and Clarabel) and with noisy constant-velocity
# proposals, and the joint formulations with those proposals.
#
#   mps-opt sweep experiments/ablation_extra.yaml --out runs/ablation_extra
#
# constrained_qp with Clarabel costs minutes per scene even here (RESULTS.md Table 2), so
# that cell stays off the 13-scene grid (batched_ipm, 4x Clarabel's time here, is left
# out; tests/solvers checks its agreement); with noisy constant-velocity
# proposals nearly every trajectory is distinct and breaks a limit, so even the active set
# takes about 2 minutes per small scene. OSQP reaches the same optimum about 6x slower than
# Clarabel (`mps-opt bench solvers`) and is left out. Same settings as ablation.yaml:
# 32 rollouts x 80 steps, J = 60, horizon 80, replanning every 10 steps.
name: ablation_extra
scenarios:
  - ${shared}/data/womd/json/gpudrive_tfrecord-00000-of-00150_2a173b334be3d32c.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00000-of-01000_222.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00001-of-01000_307.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00002-of-01000_407.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00031-of-01000_45.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-ab2a72c63f8fd589.json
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
