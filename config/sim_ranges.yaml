# sim_ranges: simulated two-way ranging (use together with config/layout.yaml).
# Values equal the node's declared defaults (doc/parameters.md), except those marked
# "override"; test/test_param_docs.py checks both. The key /**/sim_ranges keeps the section
# applied in a namespace.
/**/sim_ranges:
  ros__parameters:
    host_frame: host
    tracked_frame: tracked
    rate: 10.0             # epochs per second; each epoch measures every tag-anchor pair once
    schedule: spread       # spread: pairs one after another over the epoch; burst: all at once
    range_sigma: 0.05      # m, Gaussian noise (the paper's 5 cm)
    min_range: 0.0
    max_range: 100.0
    seed: 0
    # Radio effects beyond the paper's Gaussian noise (all off by default):
    nlos_probability: 0.0  # chance that a range is a one-sided NLOS outlier
    nlos_mean: 1.0         # m, mean extra length of an outlier (exponential)
    dropout_probability: 0.0
    link_bias_sigma: 0.0   # m, std of random constant per-link biases
    calibration_file: ''   # or a calibration params file whose biases/sigmas are simulated
    imu_rate: 0.0          # Hz of simulated host/imu and tracked/imu (0: off)
    imu_noise: 0.01        # rad of tilt noise per gravity direction
    # Both robots' odometry on host/odom and tracked/odom (nav_msgs/Odometry; off by default):
    odom_rate: 0.0         # Hz (0: off)
    odom_translation_noise: 0.02   # per-axis position error, fraction of the distance moved
    odom_rotation_noise: 0.0035    # rad per sqrt(s) per axis (0.2 deg over 1 s)
    odom_yaw_drift: 0.0    # rad/s, constant yaw-rate error
    host_motion: static    # static | circle: the host's world motion (relative motion unchanged)
    host_radius: 5.0       # m, the host's circle
    host_speed: 0.5        # m/s along it
    motion: helix          # override (default circle): static | circle | helix | random_walk
    position: [10.0, 0.0, 1.0]   # static pose / random-walk start (m, in the host frame)
    rpy: [0.0, 0.0, 0.0]         # static orientation (rad)
    radius: 10.0           # circle/helix: the paper's d = 10 m
    angular_speed: 0.1     # rad/s around the host
    altitude: 1.0          # m
    z_amplitude: 1.0       # m
    z_period: 30.0         # s
    tilt_amplitude: 0.1    # rad of roll/pitch rocking
    walk_speed: 0.5
    walk_time_constant: 5.0
    min_distance: 3.0
    max_distance: 15.0
