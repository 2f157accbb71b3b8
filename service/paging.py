"""Keyset page cursors, shared by the jobs and the scenes lists (newest first).

A cursor is the last row's created_at (microseconds since the epoch, UTC) and id. Every string
the pattern admits decodes, so the API's schema says exactly which cursors are valid.
"""

from __future__ import annotations

import re
from datetime import datetime, timedelta, timezone

from sqlalchemy import and_, or_

from service.problems import Problem

CURSOR_PATTERN = r"^[0-9]{1,16}_[0-9a-f]{32}$"
_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


def encode_cursor(row) -> str:
    """The cursor after ``row`` (a Job or a Scene: anything with created_at and id)."""
    created = row.created_at if row.created_at.tzinfo else row.created_at.replace(tzinfo=timezone.utc)
    return f"{(created - _EPOCH) // timedelta(microseconds=1)}_{row.id}"


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    """(created_at, id) of a cursor; ValueError for one that does not match CURSOR_PATTERN."""
    if not re.fullmatch(CURSOR_PATTERN, cursor):
        raise ValueError("malformed cursor")
    micros, row_id = cursor.split("_")
    return _EPOCH + timedelta(microseconds=int(micros)), row_id


def parse_cursor(cursor: str | None) -> tuple[datetime, str] | None:
    """A list route's ?cursor=: None without one, 400 bad_cursor for one that does not decode (the
    query's pattern admits only decodable cursors; this is the guard behind it)."""
    if not cursor:
        return None
    try:
        return decode_cursor(cursor)
    except (ValueError, OverflowError):
        raise Problem(400, "Malformed cursor.", "bad_cursor")


def page(session, q, model, limit: int, cursor: tuple[datetime, str] | None) -> tuple[list, str | None]:
    """One page of ``q`` (a select of ``model``), newest first, after ``cursor``; and the next cursor."""
    if cursor:
        c_at, c_id = cursor
        q = q.where(or_(model.created_at < c_at, and_(model.created_at == c_at, model.id < c_id)))
    rows = list(session.scalars(q.order_by(model.created_at.desc(), model.id.desc()).limit(limit + 1)).all())
    nxt = encode_cursor(rows[limit - 1]) if len(rows) > limit else None
    return rows[:limit], nxt
