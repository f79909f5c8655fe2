# The six ScenarioNet scenes, all held out (no option was tuned on them).
held_out: [3ece8d267ce5847c, 49c341dce1f65cdb, 53e9adfdac0eb822, 7b24d74b506c94ce,
           903f0fd7bf4a17cb, eb4b91b10ca94ff2]
tuning: []
