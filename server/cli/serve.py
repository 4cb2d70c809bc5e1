"""``stalkbot serve`` (the API server) and ``stalkbot user add`` (a user and their token).

Options left out take the environment's ``STALKBOT_*`` / ``DATABASE_URL`` values, then the
settings' defaults (:class:`server.settings.Settings`): the user's data folder, SQLite in it,
127.0.0.1:8000, the simulated robot.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from server.cli.common import Data, open_store, server_settings

API_SWITCH_INTERVAL_S = 0.001

Host = Annotated[str | None, typer.Option(help="address to listen on [127.0.0.1]")]
Port = Annotated[int | None, typer.Option(help="port to listen on [8000]")]


def serve(
    host: Host = None,
    port: Port = None,
    data: Data = None,
    robot: Annotated[str | None, typer.Option(help="robot backend: sim or hebi [sim]")] = None,
    robot_url: Annotated[
        str | None,
        typer.Option(
            help="a controller started apart (stalkbot robot run), tcp://HOST:PORT; its token "
            "from STALKBOT_ROBOT_TOKEN [a child process]"
        ),
    ] = None,
) -> None:
    """Start the stalkbot server: the operator console at / and the REST API under /api."""
    import uvicorn
    from sqlmodel import Session

    from server.app import create_app
    from server.cli.logs import configure
    from server.store.db import make_engine, migrate
    from server.store.users import add_user, has_users

    settings = server_settings(host=host, port=port, data=data, robot=robot, robot_url=robot_url)
    configure(settings.log_level)
    settings.data.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.database())
    migrate(engine)
    # No browser opens 0.0.0.0 (a container listens there): name this machine instead.
    shown_host = "localhost" if settings.host in ("0.0.0.0", "::", "") else settings.host
    with Session(engine) as session:
        if not has_users(session):
            _, token = add_user(session, "operator", "operator")
            print(
                "No users yet: created the operator 'operator'. Log in with this URL (shown "
                f"once):\n\n    http://{shown_host}:{settings.port}/?token={token}\n",
                flush=True,
            )
        else:
            print(
                f"The console: http://{shown_host}:{settings.port}/ (log in with your token; "
                "stalkbot user add NAME --role operator makes a new one)",
                flush=True,
            )
    engine.dispose()
    # The robot link's thread hands each acknowledgement to the event loop: with Python's 5 ms
    # switch interval a busy loop thread would hold an e-stop's answer back that long.
    sys.setswitchinterval(API_SWITCH_INTERVAL_S)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
    )


def user_add(
    name: Annotated[str, typer.Argument(help="the user's name (letters, digits, _ . @ -)")],
    role: Annotated[str, typer.Option(help="viewer, labeller or operator")],
    data: Data = None,
) -> None:
    """Add a user with a role and print their token (shown once, stored hashed)."""
    from sqlmodel import Session

    from server.store.users import add_user

    _, engine = open_store(data, create=True)
    with Session(engine) as session:
        user, token = add_user(session, name, role)
    print(f"added {user.role} {user.name!r}; token (shown once): {token}")
