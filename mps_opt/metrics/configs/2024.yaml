# WOSAC sim-agents metric: 2024 leaderboard metric
# Numbers from the official challenge_2024_config.textproto, as the waymo-open-dataset package
# pip 1.6.4 reads it. Code-level switches name what that package version does.
name: "2024"
package_version: "1.6.4"
# 1.6.7 scores time to collision for vehicles only; 1.6.4 for every evaluated agent.
ttc_vehicles_only: false
# 1.6.7 computes traffic-light violations (and reports the two traffic-light fields).
traffic_light_violation: false
features:
  linear_speed:
    histogram: {min_val: 0.0, max_val: 25.0, num_bins: 10, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.05
  linear_acceleration:
    histogram: {min_val: -12.0, max_val: 12.0, num_bins: 11, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.05
  angular_speed:
    histogram: {min_val: -0.628, max_val: 0.628, num_bins: 11, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.05
  angular_acceleration:
    histogram: {min_val: -3.14, max_val: 3.14, num_bins: 11, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.05
  distance_to_nearest_object:
    histogram: {min_val: -5.0, max_val: 40.0, num_bins: 10, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.1
  collision_indication:
    bernoulli: {additive_smoothing_pseudocount: 0.001}
    metametric_weight: 0.25
  time_to_collision:
    histogram: {min_val: 0.0, max_val: 5.0, num_bins: 10, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.1
  distance_to_road_edge:
    histogram: {min_val: -20.0, max_val: 40.0, num_bins: 10, additive_smoothing_pseudocount: 0.1}
    independent_timesteps: true
    metametric_weight: 0.1
  offroad_indication:
    bernoulli: {additive_smoothing_pseudocount: 0.001}
    metametric_weight: 0.25
