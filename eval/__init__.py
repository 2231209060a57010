"""eval: the paper's risk experiment on the town, end to end (``python -m eval``).

Every traversal simulated with Monte Carlo runs (:mod:`crowdsim`), each run driven by the
shipped learned controller (:mod:`train`), its risk from the accident network (:mod:`bn`), the
three leave-one-out decisions (which path, day, time)::

    from eval.config import ExperimentConfig; from eval.experiment import run_experiment
    result = run_experiment(ExperimentConfig(runs=100))
    result.accuracy   # {"path" | "day" | "time": {"accuracy", "ci_low", "ci_high", "folds"}}

``result`` is an :class:`eval.experiment.ExperimentResult` (per-run risk, folds, how the
driver drove: collisions over all runs and the chosen traversals, the colliding runs, ...);
:func:`eval.report.write_outputs` and :func:`eval.report.write_report` write it to a folder.
``python -m eval online``: offline against online re-planning at a fork
(:mod:`eval.online_experiment`).
"""
