"""Webhook payloads signed per Standard Webhooks (HMAC-SHA256; webhook-id/-timestamp/-signature)."""

from __future__ import annotations

import base64
import json
import os
import secrets
from datetime import datetime, timezone
from pathlib import Path

from standardwebhooks.webhooks import Webhook

from service.settings import Settings


def webhook_secret(settings: Settings) -> str:
    """OCM_WEBHOOK_SECRET, else one generated once into <data_dir>/webhook_secret (shared volume), mode 0600."""
    if settings.webhook_secret:
        return settings.webhook_secret
    path = Path(settings.data_dir) / "webhook_secret"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        value = "whsec_" + base64.b64encode(secrets.token_bytes(32)).decode()
        tmp = path.with_name(f".webhook_secret.{os.getpid()}.{secrets.token_hex(4)}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never readable by others, not even briefly
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(value)
            os.link(tmp, path)  # first writer wins, atomically
        except FileExistsError:
            pass
        finally:
            tmp.unlink(missing_ok=True)
    if path.stat().st_mode & 0o077:  # made by an older version (0644)
        os.chmod(path, 0o600)
    return path.read_text().strip()


def signed_request(secret: str, job: dict, msg_id: str) -> tuple[bytes, dict[str, str]]:
    body = json.dumps({"type": f"job.{job['status']}", "timestamp": datetime.now(timezone.utc).isoformat(),
                       "data": job}, separators=(",", ":"), default=str).encode()
    now = datetime.now(timezone.utc)
    signature = Webhook(secret).sign(msg_id, now, body)
    headers = {"webhook-id": msg_id, "webhook-timestamp": str(int(now.timestamp())), "webhook-signature": signature,
               "content-type": "application/json", "user-agent": "objects-can-move-webhooks/1"}
    return body, headers
