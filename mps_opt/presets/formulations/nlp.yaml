# The whole factor graph of a candidate as CasADi NLPs (IPOPT), one per group of agents
# linked by collision pairs, warm-started at the smoothed proposal; max over points ->
# log-mean-exp smooth maximum (tau below).
# Refines the best refine_top candidates after two_step scoring, then softmin among them.
# Shared settings (factor weights, fields, temperature, scoring threads) come from the
# one base, FormulationConfig in mps_opt/formulations/base.py (the paper's values);
# set any of them here to override, e.g.  weights: {collision: 2.0}
name: nlp
solver: ipopt
smoother: closed_form
refine_top: 1
smooth_max_temperature: 0.05
pair_buffer: 2.0       # m added to the reach of pairs / edge points chosen at the warm start
max_cpu_time: 60.0     # CPU s per candidate, shared by its groups (IPOPT counts CPU time too):
                       # a guard only, so that the solver's max_iter (deterministic) ends the
                       # solves; at 10 wall-clock s a loaded 2-core VM cut 21 of 256 candidates on an 84-agent scene
on_max_iterations: use  # a solve stopped by max_iter / max_cpu_time: its iterate is used, or "fallback"
split_components: true  # one NLP per group of agents linked by pairs (separable objective); false: one NLP
candidate_workers: 2    # candidates refined at once, each whole by one worker (same answers)
candidate_pool: processes # forked workers, each with its own GIL; threads: one at a time here
                       # (CasADi is not safe to call from two threads)
