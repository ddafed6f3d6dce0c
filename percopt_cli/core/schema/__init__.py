"""The experiment file's sections, one module per concept.

``scene`` (map and camera), ``render`` (images and the data set), ``perception`` (the
network, its training, the estimator), ``control`` (plant, cost, controller, simulation)
and ``bounds`` (Theorem 1); ``base`` holds the common :class:`Section`.
:mod:`percopt_cli.core.config` assembles them into :class:`ExperimentConfig` and
re-exports every name.
"""
