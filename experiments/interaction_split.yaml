# The fixed split of the 13 shared real scenes for the interaction work, chosen before any
# tuning: scenes sorted by number of sim agents (ties by scenario id), alternately tuning /
# held out, starting with tuning. Options were tuned only on `tuning`
# (experiments/interaction_tuning.yaml); results are reported on `held_out`.
tuning:            # sim agents
  - bada21415c031740            # 9
  - 2a173b334be3d32c            # 11
  - 1c365f15b70ebdbf            # 16
  - nocturne_example_scenario   # 31
  - 2bd577a009790706            # 43
  - db4edc9bd0c9d18c            # 57
  - ee519cf571686d19            # 84
held_out:
  - gpudrive_tfrecord-00001-of-01000_307   # 10
  - gpudrive_tfrecord-00031-of-01000_45    # 15
  - ab2a72c63f8fd589                       # 16
  - ef3a8f65142f41ac                       # 41
  - 637f20cafde22ff8                       # 50
  - 2af8a17d6cee3f8                        # 60
