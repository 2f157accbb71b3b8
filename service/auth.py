"""API keys as bearer tokens, stored as SHA-256 hashes; each key belongs to a tenant."""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import or_, select

from service.db import ApiKey, session_scope, utcnow
from service.problems import Problem
from service.settings import Settings

KEY_PREFIX = "ocm_"
_bearer = HTTPBearer(auto_error=False, description="An API key made with `ocm keys create --tenant NAME`.")


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(db_url: str, tenant: str) -> tuple[str, ApiKey]:
    if not tenant or len(tenant) > 200:
        raise ValueError("tenant must be 1-200 characters")
    key = KEY_PREFIX + secrets.token_urlsafe(32)
    with session_scope(db_url) as s:
        row = ApiKey(tenant=tenant, key_hash=hash_key(key), prefix=key[:12])
        s.add(row)
    return key, row


def revoke_key(db_url: str, key_or_id: str) -> int:
    with session_scope(db_url) as s:
        rows = s.scalars(select(ApiKey).where(or_(ApiKey.id == key_or_id, ApiKey.key_hash == hash_key(key_or_id)),
                                              ApiKey.revoked_at.is_(None))).all()
        for r in rows:
            r.revoked_at = utcnow()
        return len(rows)


def list_keys(db_url: str) -> list[ApiKey]:
    with session_scope(db_url) as s:
        return list(s.scalars(select(ApiKey).order_by(ApiKey.created_at)).all())


@dataclass(frozen=True)
class Caller:
    tenant: str
    key_id: str | None


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def current_caller(request: Request,
                   creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> Caller:
    settings: Settings = request.app.state.settings
    if settings.auth == "off":
        return Caller("default", None)
    challenge = {"WWW-Authenticate": 'Bearer realm="ocm"'}
    if creds is None or creds.scheme.lower() != "bearer" or not creds.credentials:
        raise Problem(401, "Missing bearer token (Authorization: Bearer KEY).", "unauthorized", challenge)
    with session_scope(settings.db_url) as s:
        row = s.scalars(select(ApiKey).where(ApiKey.key_hash == hash_key(creds.credentials))).first()
    if row is None or row.revoked_at is not None:
        raise Problem(401, "Invalid or revoked API key.", "unauthorized", challenge)
    request.state.tenant = row.tenant
    return Caller(row.tenant, row.id)
