"""The maths of one epoch: layout, range model, CRLB, priors, solver, covariance, twins."""
