# sim_ranges: simulated two-way ranging (use together with config/layout.yaml).
sim_ranges:
  ros__parameters:
    host_frame: host
    tracked_frame: tracked
    rate: 10.0             # epochs per second; each epoch measures every tag-anchor pair once
    schedule: spread       # spread: pairs one after another over the epoch; burst: all at once
    range_sigma: 0.05      # m, Gaussian noise (the paper's 5 cm)
    min_range: 0.0
    max_range: 100.0
    seed: 0
    motion: helix          # static | circle | helix | random_walk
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
