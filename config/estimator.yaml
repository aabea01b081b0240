# estimator: relative pose from UWB ranges (use together with config/layout.yaml).
# Values equal the node's declared defaults (doc/parameters.md), except those marked
# "override"; test/test_param_docs.py checks both.
estimator:
  ros__parameters:
    host_frame: host
    tracked_frame: tracked
    range_sigma: 0.05        # m, used for ranges whose message variance is 0
    epoch_mode: all_pairs    # all_pairs: solve when every pair is new; timer: solve at `rate`
    rate: 10.0               # Hz, timer mode only
    max_range_age: 0.5       # s, older ranges are stale
    max_future: 1.0          # s, ranges stamped further ahead of the clock are rejected
    warm_start_timeout: 1.0  # s, older last poses are not used as a start
    dof: 6                   # 6, or 4: x, y, z, yaw; roll/pitch from gravity, else level
    loss: huber              # huber (default: NLOS-robust) | cauchy | linear (Gaussian ML)
    loss_scale: 1.345        # robust loss scale in sigmas
    gate_sigma: 4.0          # drop ranges with |residual| > 4 sigma and re-solve
    max_residual_rms: 1.0    # m, worse fits are not published
    half_space: auto         # mirror ambiguity of flat anchors: auto | above | below
    gravity_sigma: 0.03      # rad, tilt noise of host/imu + tracked/imu gravity
    imu_timeout: 0.5         # s, older gravity is not used
    imu_lowpass: 0.1         # low-pass gain for gravity from linear_acceleration
    prior_timeout: 1.0       # s, an older uwb/prior is not used
    adaptive_sigma_window: 50      # epochs whose fits measure the real range noise (0: off)
    adaptive_sigma_threshold: 1.2  # scale sigma up only beyond this real/stated ratio
    # Unmodelled constant link biases, in the published covariance. The simulator's links are
    # unbiased (sim_ranges link_bias_sigma 0), so 0 here; an uncalibrated real radio needs
    # about 0.12 (the node's default). A calibration_file replaces it per link.
    link_bias_sigma: 0.0     # m, override (default 0.12)
    publish_unobservable: true     # publish epochs with an unobservable direction...
    unobservable_variance: 1.0e+6  # ...with this variance (m^2, rad^2) along it
    level_sigma: 0.05        # rad, 4-DOF without gravity: std of the level-robots assumption
    calibration_file: ''     # optional per-link bias/sigma params file (uwb_relpose.tools.calibrate)
    diagnostics_period: 1.0  # s
