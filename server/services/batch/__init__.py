"""Batches of detection runs over many datasets, stored and resumable.

- :mod:`server.services.batch.engines`: where the calls run (a local process pool, or Ray), behind
  one interface that other batch-like work (the tuning's trials) can use too.
- :mod:`server.services.batch.task`: what a worker runs on one dataset, its files shipped to it.
- :mod:`server.services.batch.runner`: the batch against the store: keys, resume, runs and scores
  stored.
- :mod:`server.bench.batch`: ``stalkbot bench batch``.

The run key and the time-left estimate are pure and live in :mod:`pipeline.batch`.
"""
