"""``python -m hardware.controller``: the controller process a server starts (``stalkbot robot
run`` is the same for a robot computer of its own)."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from hardware.controller.run import run_controller
from pipeline.errors import StalkbotError


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m hardware.controller")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8100)
    parser.add_argument("--robot", default="sim")
    parser.add_argument("--ready-fd", type=int, default=None)
    parser.add_argument("--parent-pid", type=int, default=None)
    args = parser.parse_args()
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        run_controller(
            args.host,
            args.port,
            os.environ.get("STALKBOT_ROBOT_TOKEN") or None,
            robot=args.robot,
            ready_fd=args.ready_fd,
            parent_pid=args.parent_pid,
        )
    except StalkbotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
