"""Tuning a pipeline's parameters from the store's labelled clouds with Optuna (issue 15).

- :mod:`server.services.tuning.space`: what a study searches (:class:`TuneParams`, the search space
  read from the pipeline's parameter model).
- :mod:`server.services.tuning.study`: the study itself: the held-out split, the trials on the local
  or the Ray engine, the trial log, the held-out scores before and after, the Optuna storage.
- :mod:`server.services.tuning.data`: the labelled clouds of the store, and twin clouds with labels
  from their truth (tests and the benchmark).
- :mod:`server.bench.tuning`: ``stalkbot bench tune``.
"""
