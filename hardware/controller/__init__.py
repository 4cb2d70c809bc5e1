"""The robot's controller in a process of its own: the control loop, the supervisor, the
routines and the backend, behind a small line-of-JSON protocol over TCP.

- :mod:`~hardware.controller.protocol`: the commands, their acknowledgements, the state stream;
- :mod:`~hardware.controller.core`: the loop thread and the motions (drive, sweep, jog,
  measure);
- :mod:`~hardware.controller.server`: the connections' thread;
- :mod:`~hardware.controller.client`: what the server's API (or a benchmark) talks through;
- :mod:`~hardware.controller.process`: the controller as a child of ``stalkbot serve``;
- :mod:`~hardware.controller.run`: the process's entry (``stalkbot robot run``);
- :mod:`~hardware.controller.loop_stats`, :mod:`~hardware.controller.field`: the loop's
  health and the twin field the simulated robot stands in.
"""
