# The interaction-aware selection and proposals, on the TUNING split of the shared real
# scenes. Every option of the factorized formulation and the idm proposal model was chosen
# on these scenes only; experiments/interaction.yaml reports on the untouched rest.
#
# The split (fixed before any tuning): the 13 shared scenes sorted by number of sim
# agents (ties by scenario id), alternately tuning / held out, starting with tuning.
#   tuning   (7): bada21415c031740 (9), 2a173b334be3d32c (11), 1c365f15b70ebdbf (16),
#                 nocturne_example_scenario (31), 2bd577a009790706 (43),
#                 db4edc9bd0c9d18c (57), ee519cf571686d19 (84)
#   held out (6): gpudrive_tfrecord-00001-of-01000_307 (10),
#                 gpudrive_tfrecord-00031-of-01000_45 (15), ab2a72c63f8fd589 (16),
#                 ef3a8f65142f41ac (41), 637f20cafde22ff8 (50), 2af8a17d6cee3f8 (60)
# Tuning runs use 8 rollouts to fit a 2-core machine; the report uses the challenge's 32.
#
#   mps-opt sweep experiments/interaction_tuning.yaml --out runs/interaction_tuning
name: interaction_tuning
scenarios:
  - ${shared}/data/womd/json/gpudrive_tfrecord-00002-of-01000_407.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00000-of-00150_2a173b334be3d32c.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00000-of-01000_222.json
  - ${shared}/data/womd/json/nocturne_example_scenario.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00005-of-00150_2bd577a009790706.json
  - ${shared}/data/womd/json/gpudrive_tfrecord-00000-of-01000_4.json
  - ${shared}/data/womd/tfrecord/ee519cf571686d19.tfrecord
metrics_config: "2024"
base:
  sim: {rollouts: 8, candidates: 60, horizon: 80, steps: 80, replan_every: 10, seed: 0}
cells:
  - name: two_step-lane_graph
    formulation: two_step
    proposal: lane_graph
  - name: factorized-lane_graph
    formulation: factorized
    proposal: lane_graph
  - name: no_refinement-idm
    formulation: no_refinement
    proposal: idm
    set: {formulation.score: false}
  - name: two_step-idm
    formulation: two_step
    proposal: idm
  - name: factorized-idm
    formulation: factorized
    proposal: idm
  # variants tried on the tuning split (RESULTS.md has their numbers)
  - name: factorized-lane_graph-prior3
    formulation: factorized
    proposal: lane_graph
    set: {formulation.prior_weight: 3.0}
  - name: factorized-lane_graph-mode
    formulation: factorized
    proposal: lane_graph
    set: {formulation.sample_sweeps: 0}
  - name: factorized-lane_graph-steps40
    formulation: factorized
    proposal: lane_graph
    set: {formulation.pair_steps: 40}
