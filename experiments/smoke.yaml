# A tiny sweep for tests and a quick try (seconds):
#   mps-opt sweep experiments/smoke.yaml --out /tmp/smoke
# 2 cells (no refinement vs the paper's two-step) on the bundled real scenario, with far
# fewer rollouts than the challenge's 32: the metrics are NOT comparable to official ones.
name: smoke
scenarios:
  - ../mps_opt/assets/637f20cafde22ff8.tfrecord
metrics_config: "2024"
base:
  sim: {rollouts: 2, candidates: 4, horizon: 20, steps: 80, replan_every: 10, seed: 0}
grid:
  - formulation: [no_refinement, two_step]
    proposal: [lane_graph]
