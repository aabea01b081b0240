# The estimator's settings for the simulator (sim_ranges, sim_bag): loaded after
# config/estimator.yaml by the demo launch files and tools/demo.sh. Only what the simulation
# makes different from a real radio.
/**/estimator:
  ros__parameters:
    # The simulated links are unbiased (sim_ranges link_bias_sigma 0): a real radio's 0.12 m
    # consider term would widen the covariance about 2.5x at the paper's 10 m for nothing.
    link_bias_sigma: 0.0
    # The simulated range noise is independent from epoch to epoch (no multipath memory).
    range_correlation_time: 0.0
    # The simulated links stay unbiased: no bias random walk for the window to follow.
    link_bias_walk: 0.0
    # The simulated odometry (sim_ranges_odometry.yaml: odom_rate 20 Hz) draws each
    # increment's position error independently, 2% of its length per axis. Between epochs
    # 0.1 s apart that is two increments, 2% / sqrt(2) = 1.41% of the distance; it simulates
    # no slip at rest and no yaw drift. (A real robot's defaults: 2%, 5 mm/sqrt(s), 0.002
    # rad/s.)
    odom_translation_noise: 0.0141
    odom_translation_floor: 0.0
    odom_yaw_drift: 0.0
