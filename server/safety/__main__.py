"""``python -m server.safety``: the safety path's process, as ``stalkbot serve`` starts it.

It listens on ``--host``/``--port`` (0: any free port, written to ``--ready-fd``), links to the
controller at ``--robot-host``/``--robot-port`` (its token in ``STALKBOT_ROBOT_TOKEN``), reads
users from the store at ``DATABASE_URL`` (kept out of the command line, which any user of the
machine can read), and stops when the server process ``--parent-pid`` is gone.

It does little, and that little must not wait: it runs under SCHED_FIFO where permitted, below
the controller's threads (so the loop still comes first) and above everything of the web side
(the API process and its workers, which cannot then delay an e-stop however busy they are);
otherwise at a raised nice level, otherwise as the server does, saying so.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading

SAFETY_PRIORITY = 20
"""SCHED_FIFO priority: under the controller's (hardware.controller.run), over any normal task."""
SAFETY_NICENESS = -10
PARENT_POLL_S = 0.2


def _raise_priority() -> None:
    """Before any thread starts, so that every thread of the process inherits it."""
    from hardware.clock import set_realtime_priority

    if set_realtime_priority(SAFETY_PRIORITY):
        return
    try:
        os.nice(SAFETY_NICENESS)
    except OSError:
        logging.getLogger("stalkbot.safety").warning(
            "the safety path runs at normal priority (SCHED_FIFO or a raised nice level needs "
            "root or CAP_SYS_NICE): a busy machine can delay its e-stops"
        )
        return
    logging.getLogger("stalkbot.safety").warning(
        "the safety path runs at nice %d, not real-time priority: a busy machine can delay its "
        "e-stops a little",
        SAFETY_NICENESS,
    )


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m server.safety")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--robot-host", default="127.0.0.1")
    parser.add_argument("--robot-port", type=int, required=True)
    parser.add_argument("--ready-fd", type=int, default=None)
    parser.add_argument("--parent-pid", type=int, default=None)
    args = parser.parse_args()
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    _raise_priority()
    import uvicorn

    from server.safety.gateway import Link, Users, build_app, wait_linked
    from server.store.db import make_engine

    try:
        sock = socket.create_server((args.host, args.port))
    except OSError as exc:
        print(
            f"error: the safety path cannot listen on {args.host}:{args.port}: {exc}",
            file=sys.stderr,
        )
        return 1
    link = Link(args.robot_host, args.robot_port, os.environ.get("STALKBOT_ROBOT_TOKEN") or None)
    link.start()
    url = os.environ.get("DATABASE_URL")
    if not url:
        print("error: the safety path needs the store's DATABASE_URL", file=sys.stderr)
        return 1
    users = Users(make_engine(url))
    wait_linked(link, 5.0)
    server = uvicorn.Server(
        uvicorn.Config(build_app(users, link), log_config=None, access_log=False, lifespan="off")
    )
    if args.parent_pid is not None:

        def watch() -> None:
            stop = threading.Event()
            while not stop.wait(PARENT_POLL_S):
                if os.getppid() != args.parent_pid:
                    server.should_exit = True
                    return

        threading.Thread(target=watch, name="stalkbot-parent", daemon=True).start()
    if args.ready_fd is not None:
        os.write(args.ready_fd, f"{sock.getsockname()[1]}\n".encode())
        os.close(args.ready_fd)
    server.run(sockets=[sock])
    link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
