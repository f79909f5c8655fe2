# Interaction-aware MPS against the paper's two_step, on all 13 shared real scenes at the
# challenge settings. The scenes split into tuning / held out by
# experiments/interaction_split.yaml; only the tuning scenes were used to choose options
# (experiments/interaction_tuning.yaml), and the held-out numbers are the ones to quote:
#
#   mps-opt sweep experiments/interaction.yaml --out runs/interaction
#   .venv/bin/python experiments/split_report.py runs/interaction/per_scenario.csv
# (RESULTS.md ran the lane_graph cells and the idm cells into two directories, with
# --cells, and passed both per_scenario.csv files to split_report.py.)
name: interaction
scenarios:
  - ${shared}/data/womd/tfrecord
  - ${shared}/data/womd/json
metrics_config: "2024"
base:
  sim: {rollouts: 32, candidates: 60, horizon: 80, steps: 80, replan_every: 10, seed: 0,
        ego_policy: joint}
cells:
  - name: two_step-lane_graph
    formulation: two_step
    proposal: lane_graph
  - name: factorized-lane_graph
    formulation: factorized
    proposal: lane_graph
  - name: no_refinement-idm          # the rule-based IDM baseline
    formulation: no_refinement
    proposal: idm
    set: {formulation.score: false}
  - name: two_step-idm
    formulation: two_step
    proposal: idm
  - name: factorized-idm
    formulation: factorized
    proposal: idm
