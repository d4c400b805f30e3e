"""The API token and the bearer check of the mutating endpoints.

The token is, in this order: the one given to `create_app`, the environment variable
FDIR_API_TOKEN, or the content of a token file (by default `<db>.token`, next to the store;
`<dbname>.token` in the current folder for a PostgreSQL store),
which is created on the first start with a random token and mode 0600. Only the
`Authorization: Bearer <token>` header is accepted: no cookie, so a web page cannot make a
browser act for the operator (no CSRF), and bodies that are not JSON, such as form posts,
are refused.
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from fastapi import HTTPException, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from fdir.service.store import local_name

TOKEN_ENV = "FDIR_API_TOKEN"
TOKEN_BYTES = 32

log = logging.getLogger("fdir.api")


class TokenError(ValueError):
    """No usable API token (an empty variable or file)."""


def resolve_token(db_path: str | Path, token: str | None = None,
                  token_file: str | Path | None = None) -> str:
    """The API token: `token`, else $FDIR_API_TOKEN, else the token file's content (the file
    is created with a new random token if it does not exist)."""
    if token is not None:
        source = "the caller"
    elif os.environ.get(TOKEN_ENV) is not None:
        token, source = os.environ[TOKEN_ENV].strip(), TOKEN_ENV
    else:
        path = Path(token_file) if token_file is not None else Path(f"{local_name(db_path)}.token")
        token, source = _read_or_create(path), str(path)
    if not token:
        raise TokenError(f"the API token from {source} is empty: set {TOKEN_ENV} to a secret,"
                         " or delete the token file to have a new one generated")
    return token


def _read_or_create(path: Path) -> str:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        if path.stat().st_mode & 0o077:
            log.warning("API token file %s can be read by other users: chmod 600 it", path)
        log.info("API token read from %s", path)
        return path.read_text().strip()
    token = secrets.token_urlsafe(TOKEN_BYTES)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    log.info("API token created in %s (mode 0600): send it as 'Authorization: Bearer <token>'",
             path)
    return token


def bearer_check(expected: str):
    """A dependency answering 401 unless the request carries `Authorization: Bearer
    <expected>` (compared in constant time)."""
    scheme = HTTPBearer(auto_error=False, description="The API token: $FDIR_API_TOKEN, or the"
                         " content of the token file (by default `<db>.token`)")
    wanted = expected.encode()

    def require_token(credentials: HTTPAuthorizationCredentials | None = Security(scheme)):
        given = credentials.credentials.encode() if credentials is not None else b""
        if not secrets.compare_digest(given, wanted):
            raise HTTPException(status_code=401, headers={"WWW-Authenticate": "Bearer"},
                                detail="missing or wrong API token: send the header"
                                       " 'Authorization: Bearer <token>'")

    return require_token


def json_body_only(request: Request):
    """A dependency answering 415 to a body declared as anything but JSON (a form post)."""
    content_type = request.headers.get("content-type")
    if content_type is None:
        return
    media = content_type.split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/")
                                            and media.endswith("+json")):
        raise HTTPException(status_code=415,
                            detail=f"the body must be JSON (Content-Type: application/json),"
                                   f" not {media or 'an empty type'}")
