"""Motion recovery, independent of the backend: the second-order state space of a discretised
elastic model (:mod:`.statespace`: its ``discretize`` is the exact discretisation in time of
M V'' + C V' + K V = f, not a spatial model) and linear-Gaussian filtering and smoothing on it, with
correlated process and measurement noise (:mod:`.kalman`: ``kalman_filter``, ``rts_smoother``,
``filter_and_smooth``). Import the modules: ``from meshfree.tracking import kalman, statespace``."""
