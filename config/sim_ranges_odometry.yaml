# Override for sim_ranges (after config/sim_ranges.yaml): both robots' odometry on host/odom and
# tracked/odom at 20 Hz, with the host driving a 5 m circle at 0.5 m/s (the relative motion
# is unchanged), so that the estimator runs its default window over time (fusion: window).
/**/sim_ranges:
  ros__parameters:
    odom_rate: 20.0
    host_motion: circle
