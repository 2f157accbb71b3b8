"""Server-side request forgery guard for webhook targets (``callback_url``).

A callback URL is checked twice: when the job is submitted (422 ``bad_callback_url``) and again
right before each delivery, because a name can resolve to another address later (DNS
rebinding). At delivery the worker connects to the very address that passed the check (the
URL's host is replaced by it, with ``Host`` and TLS SNI kept), so nothing resolves in between.

Refused: every address that is not globally routable, by Python's ``ipaddress`` classes —
loopback, private (RFC 1918, unique local, shared 100.64/10, documentation ranges), link-local
(169.254/16, fe80::/10, so also the cloud metadata address), multicast, unspecified, reserved —
also when written in another form: IPv4-mapped/-compatible IPv6, 6to4, Teredo, NAT64
(64:ff9b::/96), or the decimal/hex/short IPv4 forms (``2130706433``, ``0x7f000001``, ``127.1``)
that the system resolver turns into addresses. URLs with user info, control characters or
white space (CR/LF: header injection), or a scheme other than http/https are refused before any
lookup. ``OCM_WEBHOOK_ALLOW_PRIVATE=true`` (on-premises receivers) lets loopback and private
addresses through; link-local, metadata, multicast, unspecified and reserved stay refused.
"""

from __future__ import annotations

import concurrent.futures
import ipaddress
import re
import socket
from dataclasses import dataclass
from typing import Callable, Iterable
from urllib.parse import urlsplit

IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
Resolver = Callable[[str, int], Iterable[str]]

ALWAYS_REFUSED = {ipaddress.ip_address(a) for a in ("169.254.169.254", "fd00:ec2::254", "100.100.100.200")}
_NAT64 = ipaddress.ip_network("64:ff9b::/96")
_V4_COMPAT = ipaddress.ip_network("::/96")
MAX_URL_LENGTH = 2000
RESOLVE_TIMEOUT_S = 3.0
_pool = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="ocm-resolve")


class UnsafeURL(ValueError):
    """The URL is malformed or points where the service must not connect.

    ``retryable``: the host did not resolve (now); a later delivery attempt may look again."""

    def __init__(self, message: str, retryable: bool = False):
        super().__init__(message)
        self.retryable = retryable


@dataclass(frozen=True)
class Target:
    url: str            # the URL as given
    scheme: str
    host: str           # as written (IDNA-encoded), without brackets
    port: int
    addresses: tuple[str, ...]  # every address the host resolved to; all passed the check

    def pinned_url(self, original: str | None = None) -> str:
        """The URL with its host replaced by the first checked address (connect there, nowhere else)."""
        parts = urlsplit(original or self.url)
        addr = self.addresses[0]
        host = f"[{addr}]" if ":" in addr else addr
        netloc = f"{host}:{self.port}"
        return parts._replace(netloc=netloc).geturl()

    @property
    def host_header(self) -> str:
        default = 443 if self.scheme == "https" else 80
        host = f"[{self.host}]" if ":" in self.host else self.host
        return host if self.port == default else f"{host}:{self.port}"


def embedded_ipv4(ip: IPAddress) -> ipaddress.IPv4Address | None:
    """The IPv4 address an IPv6 address carries (mapped, compatible, 6to4, Teredo, NAT64), if any."""
    if not isinstance(ip, ipaddress.IPv6Address):
        return None
    if ip.ipv4_mapped is not None:
        return ip.ipv4_mapped
    if ip.sixtofour is not None:
        return ip.sixtofour
    if ip.teredo is not None:
        return ip.teredo[1]
    if ip in _NAT64 or (ip in _V4_COMPAT and int(ip) > 1):
        return ipaddress.IPv4Address(int(ip) & 0xFFFFFFFF)
    return None


def refusal(ip: IPAddress, allow_private: bool = False) -> str | None:
    """Why the service must not connect to ``ip`` (a short class name), or None when it may."""
    inner = embedded_ipv4(ip)
    if inner is not None:
        why = refusal(inner, allow_private)
        if why:
            return why
    if ip in ALWAYS_REFUSED:
        return "metadata"
    if ip.is_unspecified:
        return "unspecified"
    if ip.is_multicast:
        return "multicast"
    if ip.is_link_local:
        return "link-local"
    if ip.is_loopback:
        return None if allow_private else "loopback"
    if ip.is_reserved:
        return "reserved"
    if ip.is_private or not ip.is_global:
        return None if allow_private else "private"
    return None


def system_resolver(host: str, port: int) -> list[str]:
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return [info[4][0].split("%", 1)[0] for info in infos]


def _resolve(resolver: Resolver, host: str, port: int, timeout: float) -> list[str]:
    fut = _pool.submit(lambda: list(resolver(host, port)))
    try:
        return fut.result(timeout=timeout)
    except concurrent.futures.TimeoutError:
        raise UnsafeURL(f"the host {host!r} did not resolve within {timeout:g} s", retryable=True)
    except (OSError, UnicodeError) as e:
        raise UnsafeURL(f"the host {host!r} does not resolve ({type(e).__name__})", retryable=True)


def parse(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of an acceptable http(s) URL; raises UnsafeURL."""
    if not isinstance(url, str) or not url:
        raise UnsafeURL("empty URL")
    if len(url) > MAX_URL_LENGTH:
        raise UnsafeURL(f"longer than {MAX_URL_LENGTH} characters")
    if any(ord(c) <= 0x20 or ord(c) == 0x7F for c in url):
        raise UnsafeURL("control characters or white space (CR/LF) in the URL")
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as e:
        raise UnsafeURL(f"malformed URL ({e})")
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https"):
        raise UnsafeURL("the scheme must be http or https")
    if "@" in parts.netloc or parts.username is not None or parts.password is not None:
        raise UnsafeURL("user info (user:password@) is not allowed")
    if "\\" in url:
        raise UnsafeURL("backslashes are not allowed")
    host = parts.hostname or ""
    if not host:
        raise UnsafeURL("no host")
    try:
        host = host.encode("idna").decode("ascii") if not _is_ip_literal(host) else host
    except UnicodeError:
        raise UnsafeURL("the host is not a valid name")
    if port is None:
        port = 443 if scheme == "https" else 80
    if not 0 < port < 65536:
        raise UnsafeURL("bad port")
    return scheme, host, port


def _is_ip_literal(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def _numeric_ipv4(host: str) -> str | None:
    """The address of an IPv4 number in inet_aton's forms (decimal, hex, octal, short), else None."""
    if not re.fullmatch(r"[0-9a-fA-FxX.]+", host) or not re.search(r"\d", host):
        return None
    try:
        return socket.inet_ntoa(socket.inet_aton(host))
    except OSError:
        return None


def check_url(url: str, allow_private: bool = False, resolver: Resolver | None = None,
              timeout: float = RESOLVE_TIMEOUT_S) -> Target:
    """Resolve the URL's host and check every address; returns the Target or raises UnsafeURL."""
    scheme, host, port = parse(url)
    numeric = _numeric_ipv4(host)
    if _is_ip_literal(host):
        addrs = [host]
    elif numeric is not None:  # 2130706433, 0x7f000001, 127.1, 0177.0.0.1: what C resolvers make of them
        addrs = [numeric]
    else:
        addrs = _resolve(resolver or system_resolver, host, port, timeout)
    if not addrs:
        raise UnsafeURL(f"the host {host!r} has no address")
    checked = []
    for a in addrs:
        try:
            ip = ipaddress.ip_address(a)
        except ValueError:
            raise UnsafeURL(f"the host {host!r} resolved to something that is not an address")
        why = refusal(ip, allow_private)
        if why:
            raise UnsafeURL(f"the host {host!r} resolves to {ip} ({why}); the service does not call such addresses")
        checked.append(str(ip))
    return Target(url, scheme, host, port, tuple(dict.fromkeys(checked)))
