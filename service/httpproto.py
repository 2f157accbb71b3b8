"""uvicorn's HTTP protocol with its own 400 answers (unparsable requests: bad bytes in the
request line, a bad Content-Length) sent as problem+json like every other error, instead of
uvicorn's text/plain. ``ocm serve`` selects it (``http=PROTOCOL``)."""

from __future__ import annotations

import json

try:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as _Base
    _KIND = "httptools"
except ImportError:  # pragma: no cover - without httptools uvicorn uses h11
    from uvicorn.protocols.http.h11_impl import H11Protocol as _Base
    _KIND = "h11"

PROTOCOL = "service.httpproto:ProblemHTTPProtocol"


def problem_400(msg: str) -> bytes:
    body = json.dumps({"type": "https://objects-can-move.dev/problems/bad_http_request", "title": "Bad Request",
                       "status": 400, "detail": msg or "Invalid HTTP request.", "code": "bad_http_request"}).encode()
    return (b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/problem+json\r\n"
            b"content-length: " + str(len(body)).encode() + b"\r\nconnection: close\r\n\r\n" + body)


class ProblemHTTPProtocol(_Base):
    def send_400_response(self, msg: str) -> None:
        if _KIND == "h11":  # h11 keeps its own state: let it send, just with the problem body
            return super().send_400_response(msg)
        self.transport.write(problem_400(msg))
        self.transport.close()
