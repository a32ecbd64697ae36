"""Motion recovery, independent of the backend: the second-order state space of a discretised
elastic model (:mod:`.statespace`) and linear-Gaussian filtering and smoothing on it, with correlated
process and measurement noise (:mod:`.kalman`)."""
