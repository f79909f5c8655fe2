# All agents of a candidate jointly: smoothing + separating-hyperplane collision rows and
# road-edge half-planes (L1 slack penalty) by trust-region sequential convex programming.
# Refines the best refine_top candidates after two_step scoring, then softmin among them.
# Shared settings (factor weights, fields, temperature, scoring threads) come from the
# one base, FormulationConfig in mps_opt/formulations/base.py (the paper's values);
# set any of them here to override, e.g.  weights: {collision: 2.0}
name: scp
solver: osqp          # QP backend of the convexified subproblems
smoother: closed_form # the two_step smoothing before the joint refinement
refine_top: 1          # M
collision_margin: 0.1  # m between boxes
road_margin: 0.2       # m between a box and a road edge
road_agent_types: [vehicle]
road_radius: 5.0       # m: edges farther away are ignored
road_grid_cell: 1.0
road_cap: 3.0          # m of off-road violation counted at most (deeper: left alone)
penalty: 100.0         # merit per metre of violation per step
trust_radius: 2.0      # m
trust_min: 0.02
trust_max: 3.0
max_iterations: 15     # SCP iterations per candidate (each solves its QPs or certifies the stop)
heading_rounds: 3      # SCP rounds with box headings refreshed from the velocities
time_limit: 60.0       # CPU s per candidate: a guard only, so that max_iterations (deterministic)
                       # ends the candidates. CPU seconds still vary by machine: at 10 CPU s
                       # a 2-core AMD VM cut 88 of 256 candidates on an 84-agent scene (an
                       # Intel VM, counting 10 wall-clock s, cut 7)
settled_gradient: 1.0e-3 # a component that violates none of its rows and whose agents'
                       # smoothing gradient (inf-norm) is at most this keeps its states
                       # without a QP: they meet its KKT conditions up to that
                       # gradient (0: solve every component)
stop_bound: true       # stop a round where a dual bound shows its QPs could not go on (the same
                       # stop, without solving them)
skip_bound: 0.1        # components whose QPs could lower the model by little (that bound per
                       # component) keep their states while those bounds sum to at most this
                       # fraction of the stopping tolerance (0: solve every unsettled one)
qp_threads: 1          # >1: component QPs of an SCP iteration in a thread pool (same answers;
                       # no gain measured on the shared 2-core machine)
candidate_workers: 2   # candidates refined at once, each whole by one worker (same answers
                       # for any count or pool)
candidate_pool: processes # forked workers, each with its own GIL (threads: one process)
accept_ratio: 0.1
tolerance: 0.01        # stop when the predicted decrease < tolerance * (1 + merit)
qp_options:            # passed to the QP backend for the subproblems
  eps_abs: 1.0e-4
  eps_rel: 1.0e-4
  max_iter: 20000
