# Override for sim_ranges (after config/sim_ranges.yaml): the regime where the CRLB is the
# estimator's covariance, used to check NEES. Burst: every pair of an epoch is measured at one
# instant, so the truth at the pose's stamp is exact (the spread schedule's robot moves ~0.1 m
# during an epoch at 1 m/s); 6 m: the likelihood is unimodal (at 10 m a few percent of epochs
# find a second minimum, which the CRLB does not cover).
/**/sim_ranges:
  ros__parameters:
    schedule: burst
    radius: 6.0
