"""The routes' dependencies: one owns each check, so no handler repeats one.

- ``SessionDep``: a database session for the request.
- ``CurrentUser``: the user of the request's bearer token (401 without a valid one);
  ``Labeller`` / ``Operator``: the same, and at least that role (403 otherwise).
- ``CloudDep``, ``DatasetDep``, ``RunDep``, ``JobDep``, ``LabelDep``, ``ReadingDep``,
  ``PlotDep``: the object named by the path's id, or 404.
- ``JobsDep``, ``SettingsDep``: the app's job manager and settings.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Query, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Select, func
from sqlalchemy import select as sa_select
from sqlmodel import Session, SQLModel, select

from server.api.schemas import MAX_ID, Id
from server.services.jobs import JobManager
from server.settings import Settings
from server.store.models import Cloud, Dataset, Job, Label, Plot, Reading, Role, Run, User
from server.store.users import hash_token

Table = TypeVar("Table", bound=SQLModel)


async def get_session(request: Request) -> AsyncIterator[Session]:
    # Async, though the session is used by sync handlers on worker threads: a plain generator
    # dependency is entered and left on a thread of its own, two thread hops that cost every
    # request a noticeable delay. Making a Session does no I/O (it connects on first use, in the
    # handler), and closing one hands its connection back to the pool.
    # Rows keep their values after a commit, so a response is built without reloading them.
    with Session(request.app.state.engine, expire_on_commit=False) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]

_bearer = HTTPBearer(auto_error=False, description="the token `stalkbot user add` printed")


def _lookup(engine: Any, digest: str) -> User | None:
    with Session(engine) as session:
        user = session.exec(select(User).where(User.token_hash == digest)).first()
        if user is not None:
            session.expunge(user)
        return user


async def current_user(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> User:
    """The token's user; 401 with the reason when the token is missing or unknown. Known
    tokens are kept in memory, so a request that needs nothing else of the database opens no
    session (the robot's state is polled many times a second)."""
    if credentials is None:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this route needs a token: send 'Authorization: Bearer TOKEN' (stalkbot user add "
            "prints one)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    digest = hash_token(credentials.credentials)
    cache: dict[str, User] = request.app.state.users
    user = cache.get(digest)
    if user is None:
        user = await run_in_threadpool(_lookup, request.app.state.engine, digest)
        if user is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "unknown token: check it, or ask an operator for a new one",
                headers={"WWW-Authenticate": "Bearer"},
            )
        cache[digest] = user
    return user


CurrentUser = Annotated[User, Depends(current_user)]


def require(role: Role) -> Callable[[User], Awaitable[User]]:
    """A dependency: the current user, if their role is at least ``role`` (403 otherwise)."""

    async def check(user: CurrentUser) -> User:
        if Role(user.role).rank < role.rank:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"{user.name} is a {user.role}; this needs a {role} or above",
            )
        return user

    return check


Labeller = Annotated[User, Depends(require(Role.labeller))]
Operator = Annotated[User, Depends(require(Role.operator))]


def one_or_404(session: Session, table: type[Table], ident: int, what: str) -> Table:
    """Row ``ident`` of ``table``, or a 404 saying which ``what`` does not exist."""
    row = session.get(table, ident)
    if row is None or getattr(row, "deleted_at", None) is not None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"{what} {ident} does not exist")
    return row


# The object dependencies need the current user, so a request without a valid token is a 401
# whether or not the id exists (a 404 would tell a stranger which ids do).


def _cloud(cloud_id: Id, session: SessionDep, user: CurrentUser) -> Cloud:
    return one_or_404(session, Cloud, cloud_id, "cloud")


def _dataset(dataset_id: Id, session: SessionDep, user: CurrentUser) -> Dataset:
    return one_or_404(session, Dataset, dataset_id, "dataset")


def _run(run_id: Id, session: SessionDep, user: CurrentUser) -> Run:
    return one_or_404(session, Run, run_id, "run")


def _job(job_id: Id, session: SessionDep, user: CurrentUser) -> Job:
    return one_or_404(session, Job, job_id, "job")


def _label(label_id: Id, session: SessionDep, user: CurrentUser) -> Label:
    return one_or_404(session, Label, label_id, "label")


def _reading(reading_id: Id, session: SessionDep, user: CurrentUser) -> Reading:
    return one_or_404(session, Reading, reading_id, "reading")


def _plot(plot_id: Id, session: SessionDep, user: CurrentUser) -> Plot:
    return one_or_404(session, Plot, plot_id, "plot")


CloudDep = Annotated[Cloud, Depends(_cloud)]
DatasetDep = Annotated[Dataset, Depends(_dataset)]
RunDep = Annotated[Run, Depends(_run)]
JobDep = Annotated[Job, Depends(_job)]
LabelDep = Annotated[Label, Depends(_label)]
ReadingDep = Annotated[Reading, Depends(_reading)]
PlotDep = Annotated[Plot, Depends(_plot)]


async def _jobs(request: Request) -> JobManager:
    return request.app.state.jobs  # type: ignore[no-any-return]


async def _settings(request: Request) -> Settings:
    return request.app.state.settings  # type: ignore[no-any-return]


JobsDep = Annotated[JobManager, Depends(_jobs)]
SettingsDep = Annotated[Settings, Depends(_settings)]


class Paging:
    """``?limit=`` and ``?offset=`` of a list route, and the page they select."""

    def __init__(self, limit: int, offset: int) -> None:
        self.limit, self.offset = limit, offset

    def page(self, session: Session, query: Select[Any]) -> tuple[list[Any], int]:
        """The rows of ``query`` on this page, and how many there are in all."""
        total = session.exec(  # type: ignore[call-overload]
            sa_select(func.count()).select_from(query.order_by(None).subquery())
        ).one()[0]
        rows = session.exec(query.limit(self.limit).offset(self.offset)).all()
        return list(rows), int(total)


async def _paging(
    limit: Annotated[int, Query(ge=1, le=1000, description="at most this many items")] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_ID, description="skip this many items first")] = 0,
) -> Paging:
    # async: a plain function dependency would cost the request a thread hop.
    return Paging(limit, offset)


PagingDep = Annotated[Paging, Depends(_paging)]
