# estimator: relative pose from UWB ranges (use together with config/layout.yaml).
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
    dof: 6                   # 6, or 4 for x, y, z, yaw with level robots
    loss: linear             # linear (Gaussian ML) | huber | cauchy
    loss_scale: 1.345        # robust loss scale in sigmas
    max_residual_rms: 1.0    # m, worse fits are not published
    diagnostics_period: 1.0  # s
