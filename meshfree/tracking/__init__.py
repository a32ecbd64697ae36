"""Motion recovery, independent of the backend: the second-order state space of a discretised
elastic model (:mod:`.statespace`: its ``discretize`` is the exact discretisation in time of
M V'' + C V' + K V = f, not a spatial model), linear-Gaussian filtering and smoothing on it, with
correlated process and measurement noise (:mod:`.kalman`: ``kalman_filter``, ``rts_smoother``,
``filter_and_smooth``), and a reduced-order filter for large models (:mod:`.reduced`: the lowest modes of
(K, M) plus static corrections for the load patterns, the exact modal discretisation and an
update on measurements compressed once to the reduced size). Import the modules: ``from meshfree.tracking import kalman, reduced, statespace``."""
