"""``stalkbot robot run``: the robot's controller as a process of its own, for a robot computer
apart from the console's (``stalkbot serve --robot-url tcp://HOST:PORT`` then connects to it).
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Annotated

import typer

from hardware.controller.run import ControllerAddress
from pipeline.errors import StalkbotError
from server.cli.common import default


def run(
    host: Annotated[str, typer.Option(help="address to listen on")] = default(
        ControllerAddress, "host"
    ),
    port: Annotated[int, typer.Option(help="port to listen on")] = default(
        ControllerAddress, "port"
    ),
    robot: Annotated[str, typer.Option(help="robot backend: sim or hebi")] = "sim",
) -> None:
    """Run the robot's controller (its 250 Hz loop, supervisor and routines) on its own.

    Clients present the token of STALKBOT_ROBOT_TOKEN; on an address other than 127.0.0.1 a
    token is required."""
    from hardware.controller.run import run_controller

    token = os.environ.get("STALKBOT_ROBOT_TOKEN") or None
    if token is None and host not in ("127.0.0.1", "localhost", "::1"):
        raise StalkbotError(
            f"listening on {host} needs a token: set STALKBOT_ROBOT_TOKEN (and give the server "
            "the same one)"
        )
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    run_controller(host, port, token, robot=robot)
