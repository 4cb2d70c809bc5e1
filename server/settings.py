"""The server's settings, from the environment (``STALKBOT_*``, ``DATABASE_URL``) or ``serve``'s
options, with embedded defaults: nothing needs configuring to start."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import platformdirs
from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def _default_data() -> Path:
    return Path(platformdirs.user_data_dir("stalkbot", appauthor=False))


class Settings(BaseSettings):
    """Where the server keeps its data, which database and robot it uses, where it listens.

    ``data`` holds the SQLite database (unless ``database_url`` names another), the clouds and
    the datasets; it is the user's data folder (platformdirs) unless ``STALKBOT_DATA`` says
    otherwise. ``database_url`` is an SQLAlchemy URL (``DATABASE_URL`` or
    ``STALKBOT_DATABASE_URL``), e.g. ``postgresql+psycopg://user:pw@localhost/stalkbot``.
    """

    model_config = SettingsConfigDict(env_prefix="STALKBOT_", extra="ignore")

    data: Path = Field(default_factory=_default_data)
    database_url: str | None = Field(
        None, validation_alias=AliasChoices("DATABASE_URL", "STALKBOT_DATABASE_URL")
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    robot: Literal["sim", "hebi"] = "sim"
    robot_url: str | None = Field(
        None,
        description="a controller already running (stalkbot robot run), as tcp://HOST:PORT; "
        "without it the server starts the robot's controller as a child process",
    )
    robot_token: str | None = Field(
        None, description="the token the controller at robot_url asks for (STALKBOT_ROBOT_TOKEN)"
    )
    viewer_port: int = Field(8080, ge=0, le=65535)
    safety_port: int = Field(
        8001,
        ge=0,
        le=65535,
        description="where the safety path (the e-stop and the heartbeat in a process of their "
        "own) listens, on the API's host; 0: any free port",
    )
    viewer_host: str | None = Field(
        None,
        description="the host name the browser should use for the 3-D view, which must be a "
        "different site from the console's address (e.g. the robot's IP address when the "
        "console is opened by its name), so that Chromium runs the view in a process of its "
        "own; unset, a console on localhost gets it on 127.0.0.1 and vice versa",
    )
    workers: int = Field(default_factory=lambda: max(1, os.cpu_count() or 1), ge=1)
    max_upload_bytes: int = Field(512 * 1024 * 1024, gt=0)
    log_level: str = "INFO"
    warm_workers: bool = Field(
        True, description="start the worker processes with the server, not with the first job"
    )
    viewer_max_points: int = Field(
        25_000,
        ge=1000,
        description="the 3-D view's drawing budget: most points of a cloud it draws (a seeded "
        "random subset; a click is picked on all of them), what a browser without a GPU "
        "(software WebGL) still turns at several frames a second; more with a GPU",
    )
    max_jobs_per_user: int = Field(
        4,
        ge=1,
        description="most jobs one user may have queued or running at once (the robot's "
        "motions not counted); a submit over it is refused with 429 and Retry-After",
    )
    max_jobs_total: int = Field(
        16,
        ge=1,
        description="most jobs the server may have queued or running at once, every user's "
        "together (the robot's motions not counted); a submit over it is refused with 429",
    )
    starter_field: bool = Field(
        True,
        description="with no datasets yet, generate a small twin field on the first start and "
        "stand the simulated robot in it, so the console has something to show",
    )

    def database(self) -> str:
        """The database URL: ``database_url``, or the SQLite file in ``data``."""
        return self.database_url or f"sqlite:///{self.data / 'stalkbot.db'}"
