"""The safety path: the e-stop and the heartbeat in a process of their own
(:mod:`server.safety.gateway`, run as ``python -m server.safety``)."""
