"""Users and their tokens: tokens are random, shown once, and stored as their SHA-256.

A token carries 256 random bits, so a plain SHA-256 is enough to store it: a slow password hash
guards against guessing low-entropy passwords, which these are not, and would cost every
request several milliseconds.
"""

from __future__ import annotations

import hashlib
import re
import secrets

from sqlmodel import Session, select

from pipeline.errors import StalkbotError
from server.store.models import Role, User

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$")


def new_token() -> str:
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def add_user(session: Session, name: str, role: Role | str) -> tuple[User, str]:
    """A new user with a fresh token; returns the user and the token (shown once)."""
    if not NAME.match(name):
        raise StalkbotError(
            f"user name {name!r}: use 1-64 letters, digits and _ . @ - (starting with a letter "
            "or digit)"
        )
    try:
        role = Role(role)
    except ValueError:
        raise StalkbotError(
            f"unknown role {role!r}; use one of {', '.join(r.value for r in Role)}"
        ) from None
    if session.exec(select(User).where(User.name == name)).first() is not None:
        raise StalkbotError(f"a user named {name!r} exists already")
    token = new_token()
    user = User(name=name, role=role, token_hash=hash_token(token))
    session.add(user)
    session.commit()
    session.refresh(user)
    return user, token


def user_for_token(session: Session, token: str) -> User | None:
    return session.exec(select(User).where(User.token_hash == hash_token(token))).first()


def has_users(session: Session) -> bool:
    return session.exec(select(User.id).limit(1)).first() is not None
