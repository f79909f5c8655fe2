# The ablation of trajectory refinement (the MPS paper's Table "MTR+RAND vs MPS", extended
# to the toolkit's formulations and solver backends), over all real scenarios available.
#
#   mps-opt sweep experiments/ablation.yaml --out runs/ablation [--executor ray --workers W]
#
# Rows: per proposal model, no refinement (one candidate uniformly at random, the paper's
# "+RAND" row) and the paper's two_step; with lane-graph proposals also two_step solved by
# Gauss-Newton (same optimum, different cost), constrained_qp (hard speed, acceleration
# and road-edge limits; the compiled active set) and the joint formulations scp and nlp.
# scp / nlp with the other proposal models and constrained_qp's other QP backends are in
# ablation_extra.yaml (the same 13 scenes).
# Cost (sums of per-scene wall times; RESULTS.md): scp 78 min and nlp 169 min on a 2-core
# Intel Xeon VM under load; scp 92 (67 since it skips settled components), nlp 89 and
# constrained_qp 5.4 min on a 2-core AMD EPYC VM (two workers, reruns side by side); the
# other cells 0.5-6 min each.
# Challenge settings: 32 rollouts x 80 steps, J = 60 candidates, horizon 80, replanning
# every 10 steps (1 Hz). ${shared} is --shared DIR or $MPS_OPT_SHARED.
# To fit a small machine, pass a subset: --scenarios FILE ... and/or --cells NAME ...
name: ablation
scenarios:
  - ${shared}/data/womd/tfrecord
  - ${shared}/data/womd/json
metrics_config: "2024"   # the leaderboard the paper reports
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
  # --- lane-graph proposals (the strongest model without training) ---
  - name: no_refinement-lane_graph
    formulation: no_refinement
    proposal: lane_graph
    set: {formulation.score: false}   # the draw is uniform; energies are not needed
  - name: two_step-closed_form-lane_graph
    formulation: two_step
    solver: closed_form
    proposal: lane_graph
  - name: two_step-gauss_newton-lane_graph
    formulation: two_step
    solver: gauss_newton
    proposal: lane_graph
  - name: constrained_qp-active_set-lane_graph
    formulation: constrained_qp
    solver: active_set
    proposal: lane_graph
  - name: scp-lane_graph
    formulation: scp
    proposal: lane_graph
  - name: nlp-ipopt-lane_graph
    formulation: nlp
    solver: ipopt
    proposal: lane_graph
  # --- noisy constant-velocity proposals (a weak, unimodal-ish model) ---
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
  # --- the learned proposal (small MTR-style transformer; its demo checkpoint was trained
  #     on the two TFRecord scenes, so its rows there are in-sample) ---
  - name: no_refinement-learned
    formulation: no_refinement
    proposal: learned
    set: {formulation.score: false}
  - name: two_step-closed_form-learned
    formulation: two_step
    solver: closed_form
    proposal: learned
