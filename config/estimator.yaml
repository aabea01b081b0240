# estimator: relative pose from UWB ranges on a real radio (use with config/layout.yaml).
# Every value is the node's declared default (doc/parameters.md; test/test_param_docs.py
# checks it): this file lists them to be edited. The simulator's demo adds
# config/sim_estimator.yaml on top. The key /**/estimator keeps the section applied when the
# node runs in a namespace (ros2 launch ... namespace:=robot2).
/**/estimator:
  ros__parameters:
    host_frame: host
    tracked_frame: tracked
    range_sigma: 0.05        # m, used for ranges whose message variance is 0
    epoch_mode: all_pairs    # all_pairs: solve when every pair is new; timer: solve at `rate`
    rate: 10.0               # Hz, timer mode only
    max_range_age: 0.5       # s, older ranges are stale
    max_future: 0.2          # s, ranges stamped further ahead of the clock are rejected
    clock_reset: 2.0         # s, a jump back this far is a vote for a new timeline
    warm_start_timeout: 1.0  # s, older last poses are not used as a start
    dof: 6                   # 6, or 4: x, y, z, yaw; roll/pitch from gravity, else level
    loss: huber              # huber (default: NLOS-robust) | cauchy | linear (Gaussian ML)
    loss_scale: 1.345        # robust loss scale in sigmas
    gate_sigma: 4.0          # drop ranges with |residual| > 4 sigma and re-solve
    max_residual_rms: 1.0    # m, worse fits are not published
    integrity_false_alarm: 0.001   # chi-square test of each fit; a failed one drops its worst range
    min_redundancy: 2        # spare ranges beyond the DOF an epoch needs to be solved
    half_space: auto         # mirror ambiguity of flat anchors: auto | above | below
    gravity_sigma: 0.03      # rad, tilt noise of host/imu + tracked/imu gravity
    imu_timeout: 0.5         # s, older gravity is not used
    imu_lowpass: 0.1         # low-pass gain for gravity from linear_acceleration
    imu_max_acceleration_error: 0.5  # fraction of g: an Imu acceleration further off is rejected
    prior_timeout: 1.0       # s, an older uwb/prior is not used
    adaptive_sigma_window: 50      # epochs whose fits measure the real range noise (0: off)
    adaptive_sigma_threshold: 1.2  # scale sigma up only beyond this real/stated ratio
    # Unmodelled constant link biases, in the published covariance: about 0.12 m on an
    # uncalibrated radio. A calibration_file replaces it per link.
    link_bias_sigma: 0.12    # m
    publish_unobservable: true     # publish epochs with an unobservable direction...
    unobservable_variance: 1.0e+6  # ...with this variance (m^2, rad^2) along it
    level_sigma: 0.05        # rad, 4-DOF without gravity: std of the level-robots assumption
    calibration_file: ''     # optional per-link bias/sigma params file (uwb_relpose.tools.calibrate)
    diagnostics_period: 1.0  # s
