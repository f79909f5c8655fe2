# Defaults of the `idm` proposal model (mps_opt/proposals/idm.py).
# Distances m, speeds m/s, accelerations m/s^2, times s, angles rad.
# A [lo, hi] pair is a range: every (route, parameter set) mode draws its value uniformly
# from it; a single number is a fixed value. Override any key with
# --set proposal.options.<key>=VALUE, e.g. proposal.options.vehicle.T=[1.2,1.8].

param_sets: 8            # IDM parameter draws per route (modes per route)
cv_weight: 0.03          # weight of one constant-velocity mode per lane-matched agent
start_prior: 0.2         # probability that an agent at rest on a lane starts moving
blend_seconds: 1.5       # the initial offset from the lane centre fades out over the
blend_min_distance: 6.0  # distance covered in blend_seconds at the current speed, >= this
stopped_speed: 0.5       # slower than this an agent counts as at rest
parked_lateral: 2.0      # at rest and farther than this from every lane centre: parked
default_speed_limit: 11.0  # desired-speed reference on lanes without a speed limit

interaction:
  lateral_margin: 0.5      # added to the two half widths when testing path overlap
  pedestrian_margin: 1.0   # the same for pedestrians (their samples wander)
  pedestrian_clear_factor: 1.5  # pedestrians keep a crossing zone this much longer
  same_heading: 0.6        # a path point within this angle of the route is following it
  opposite_heading: 2.6    # beyond this angle it is oncoming and ignored
  time_margin: 1.0         # arrival times closer than this are a tie (right of way decides)
  tie_seconds: 0.25        # closer still: the agent coming from the right goes first
  yield_margin: 1.0        # a yielding agent's virtual leader stands this far before the zone
  clear_buffer: 1.0        # the zone stays blocked this long after the other agent left it
  path_step: 2.0           # spacing of the points of the other agents' predicted paths
  min_arrival_speed: 2.0   # arrival times of slow agents use at least this speed
  turn_angle: 0.35         # a heading change above this before the conflict is a turn
  max_leader_decel: 4.0    # a leader's current deceleration is extrapolated up to this

vehicle:
  v0_limit_factor: [0.7, 1.1]    # desired speed = factor x lane speed limit ...
  v0_current_factor: [0.85, 1.15]  # ... or factor x current speed (moving agents)
  current_share: 0.5             # fraction of the parameter sets that use the current speed
  T: [1.0, 2.0]                  # desired time gap
  s0: 2.0                        # minimum gap at rest, bumper to bumper
  a_max: [1.0, 2.5]              # maximum acceleration
  b: [1.5, 3.0]                  # comfortable deceleration
  delta: 4.0                     # free-road acceleration exponent
  b_max: 8.0                     # hardest braking
  stop_decel: 6.0                # a red light / stop sign needing more braking is passed
  caution_decel: 3.0             # a yellow light needing more braking is passed

cyclist:
  v0_limit_factor: [0.3, 0.5]
  v0_current_factor: [0.85, 1.15]
  current_share: 0.7
  T: [1.0, 2.0]
  s0: 1.5
  a_max: [0.8, 1.5]
  b: [1.0, 2.0]
  delta: 4.0
  b_max: 5.0
  stop_decel: 4.0
  caution_decel: 2.0
