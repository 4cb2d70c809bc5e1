"""stalkbot's interfaces over :mod:`pipeline` and :mod:`hardware`, laid out by layer.

- :mod:`server.api`: the FastAPI routers, with their request and response models
  (``schemas``, ``robot_models``) and the dependencies they share (``deps``, ``robot_deps``);
- :mod:`server.services`: what the routes and the CLI call: the robot's client, the job
  manager, the workers' tasks, the 3-D viewer, twins, batches, tuning and the exports;
- :mod:`server.store`: the SQL models and the functions that read and write them;
- :mod:`server.cli`: the ``stalkbot`` command; :mod:`server.bench`: the server's benchmarks;
- :mod:`server.safety`: the e-stop's own process; :mod:`server.app`: the application, which
  wires the routers to the services.

Dependencies point down that list (api -> services -> store), never back; tests hold it.
"""
