# The interaction cells on the six real WOMD scenes stored as ScenarioNet pickles (20 s
# scenes; the reader cuts steps 0..90 with the current step 10 and picks evaluated agents
# by its documented rule). No option was tuned on them: they are held out like the
# held-out split of experiments/interaction_split.yaml.
#
#   mps-opt sweep experiments/interaction_scenarionet.yaml --out runs/interaction_scenarionet
name: interaction_scenarionet
scenarios:
  - ${shared}/data/scenarionet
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
  - name: two_step-idm
    formulation: two_step
    proposal: idm
  - name: factorized-idm
    formulation: factorized
    proposal: idm
