"""``GET /api/health`` (no token needed) and ``GET /api/me`` (who the token belongs to)."""

from fastapi import APIRouter

from server.api.deps import CurrentUser
from server.api.responses import SIGNED_IN
from server.api.schemas import Health, Me

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health)
async def health() -> Health:
    """The server is up."""
    return Health()


@router.get("/me", response_model=Me, responses=SIGNED_IN)
async def me(user: CurrentUser) -> Me:
    """The user of the request's token and their role."""
    return Me(id=int(user.id or 0), name=user.name, role=user.role)
