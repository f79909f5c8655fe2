# Interaction-aware MPS against the paper's two_step, on all 13 shared real scenes at the
# challenge settings. The scenes split into tuning / held out by
# experiments/interaction_split.yaml; only the tuning scenes were used to choose options
# (experiments/interaction_tuning.yaml), and the held-out numbers are the ones to quote:
#
#   mps-opt sweep experiments/interaction.yaml --out runs/interaction
#   .venv/bin/python experiments/split_report.py runs/interaction/per_scenario.csv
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
