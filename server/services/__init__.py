"""What the routers and the CLI call: the robot's client (``robot``), the job manager
(``jobs``), the workers' calls (``tasks``), the 3-D viewer (``viewer``), twin fields
(``datasets``), batches, tuning and the exports. Services use :mod:`server.store`, never a
router."""
