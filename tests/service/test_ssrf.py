"""Webhook targets (callback_url) cannot reach the service's own network: refused at submit
(real HTTP, real API process) and again at delivery (the worker's delivery function with a
stubbed resolver: DNS rebinding). Refused addresses are only ever tested by their refusal; the
only listeners connected to are the ones these tests start on 127.0.0.1, and they count
every connection they accept."""

from __future__ import annotations

import ipaddress
import socket
import threading
import time
import uuid

import pytest

from service import netguard
from svc_harness import submit

PROBLEM = "application/problem+json"
SECRET = "whsec_" + "MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"


class Listener:
    """A TCP listener on 127.0.0.1 counting accepted connections; answers each with `reply`."""

    def __init__(self, reply: bytes = b"HTTP/1.1 204 No Content\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.accepted = 0
        self.requests: list[bytes] = []
        self.reply = reply
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.accepted += 1
            with conn:
                conn.settimeout(2)
                data = b""
                try:
                    while b"\r\n\r\n" not in data:
                        chunk = conn.recv(65536)
                        if not chunk:
                            break
                        data += chunk
                    self.requests.append(data)
                    conn.sendall(self.reply)
                except OSError:
                    pass

    def close(self):
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


@pytest.fixture()
def listener():
    ln = Listener()
    yield ln
    ln.close()


def refused_urls(port: int) -> list[str]:
    """The issue's list: every form that reached the service's own host or network before."""
    return [
        f"http://127.0.0.1:{port}/hook", f"http://localhost:{port}/hook", f"http://2130706433:{port}/hook",
        f"http://0x7f000001:{port}/hook", f"http://127.1:{port}/hook", f"http://0177.0.0.1:{port}/hook",
        f"http://0.0.0.0:{port}/hook", f"http://[::1]:{port}/hook", f"http://[::ffff:127.0.0.1]:{port}/hook",
        f"http://[::ffff:7f00:1]:{port}/hook", f"http://[64:ff9b::7f00:1]:{port}/hook",
        f"http://[2002:7f00:1::]:{port}/hook", "http://169.254.169.254/latest/meta-data/",
        "http://[fe80::1]/hook", "http://10.0.0.1/hook", "http://172.16.0.1/hook", "http://192.168.1.1/hook",
        "http://100.64.0.1/hook", "http://[fd00::1]/hook", "http://[fd00:ec2::254]/", "http://224.0.0.1/hook",
        "http://[ff02::1]/hook", "http://240.0.0.1/hook", "http://255.255.255.255/hook", "http://[::]/hook",
        f"http://user:pw@127.0.0.1:{port}/hook", f"http://example.com@127.0.0.1:{port}/hook",
        f"http://127.0.0.1:{port}/hook\r\nX-Injected: 1", f"http://127.0.0.1:{port}/ho\nok",
        "ftp://example.com/", "file:///etc/passwd", "gopher://127.0.0.1:6379/_FLUSHALL", "http:///nohost",
        f"http://127.0.0.1:{port}\\@example.com/",
    ]


# --- the check itself ---------------------------------------------------------------------------

def _no_lookup(host, port):
    raise AssertionError(f"looked up {host!r}")


@pytest.mark.parametrize("url", refused_urls(8080))
def test_each_refused_form_is_refused_by_the_check(url):
    stub = lambda h, p: ["127.0.0.1"] if h == "localhost" else _no_lookup(h, p)  # noqa: E731
    with pytest.raises(netguard.UnsafeURL):
        netguard.check_url(url, resolver=stub)


def test_public_addresses_pass_and_names_are_resolved_by_the_resolver_given():
    seen = []

    def stub(host, port):
        seen.append((host, port))
        return ["93.184.216.34", "2606:2800:220:1::1"]

    t = netguard.check_url("https://hooks.example.com/x?y=1", resolver=stub)
    assert seen == [("hooks.example.com", 443)]
    assert t.addresses == ("93.184.216.34", "2606:2800:220:1::1")
    assert t.pinned_url() == "https://93.184.216.34:443/x?y=1" and t.host_header == "hooks.example.com"
    assert netguard.check_url("http://8.8.8.8:8080/", resolver=_no_lookup).pinned_url() == "http://8.8.8.8:8080/"


def test_a_name_with_any_bad_address_is_refused():
    with pytest.raises(netguard.UnsafeURL, match="private"):
        netguard.check_url("http://mixed.example/", resolver=lambda h, p: ["93.184.216.34", "10.1.2.3"])
    with pytest.raises(netguard.UnsafeURL, match="metadata"):
        netguard.check_url("http://meta.example/", resolver=lambda h, p: ["169.254.169.254"])


def test_the_machines_own_name_is_refused_unless_it_is_public():
    host = socket.gethostname()
    try:
        addrs = {a[4][0] for a in socket.getaddrinfo(host, 80, type=socket.SOCK_STREAM)}
    except OSError:
        addrs = set()
    public = addrs and all(netguard.refusal(ipaddress.ip_address(a.split("%")[0])) is None for a in addrs)
    if public:
        assert netguard.check_url(f"http://{host}/").addresses
    else:
        with pytest.raises(netguard.UnsafeURL):
            netguard.check_url(f"http://{host}/")


def test_allow_private_lets_loopback_and_private_through_but_not_link_local_or_metadata():
    for url in ("http://127.0.0.1:9/", "http://[::1]:9/", "http://10.0.0.1/", "http://[fd00::1]/", "http://127.1/"):
        assert netguard.check_url(url, allow_private=True, resolver=_no_lookup).addresses
    for url in ("http://169.254.169.254/", "http://[fe80::1]/", "http://0.0.0.0/", "http://224.0.0.1/",
                "http://[fd00:ec2::254]/", "http://240.0.0.1/", "http://u:p@127.0.0.1/", "http://127.0.0.1/\r\n"):
        with pytest.raises(netguard.UnsafeURL):
            netguard.check_url(url, allow_private=True, resolver=_no_lookup)


def test_a_hanging_resolver_is_given_up_on_in_time():
    t0 = time.monotonic()
    with pytest.raises(netguard.UnsafeURL) as e:
        netguard.check_url("http://slow.example/", resolver=lambda h, p: time.sleep(3) or ["8.8.8.8"], timeout=0.5)
    assert e.value.retryable and time.monotonic() - t0 < 2


# --- at submit, over real HTTP ------------------------------------------------------------------

@pytest.fixture(scope="module")
def svc(deployment_factory):
    d = deployment_factory("sqlite")
    d.start_api()
    d.key = d.new_key("ssrf")
    return d


def test_submit_refuses_every_form_and_nothing_connects(svc, pair, listener):
    with svc.client(svc.key) as c:
        before = c.get("/v1/jobs", params={"limit": 100}).json()["items"]
        for url in refused_urls(listener.port):
            r = submit(c, pair, config=None, callback_url=url)
            assert r.status_code == 422, (url, r.status_code, r.text)
            assert r.headers["content-type"].startswith(PROBLEM)
            assert r.json()["code"] == "bad_callback_url", (url, r.json())
        assert c.get("/v1/jobs", params={"limit": 100}).json()["items"] == before  # no job was made
        assert not list((svc.data_dir / "uploads").iterdir())
        ok = submit(c, pair, config=None, callback_url="http://93.184.216.34/hook")  # public: accepted
        assert ok.status_code == 202, ok.text
        c.post(f"/v1/jobs/{ok.json()['id']}/cancel")
    time.sleep(0.5)
    assert listener.accepted == 0


# --- at delivery (the worker's function, a stubbed resolver) --------------------------------------

@pytest.fixture()
def store(tmp_path):
    from service.db import migrate
    from service.settings import Settings

    def make(**kw):
        s = Settings(data_dir=tmp_path / "data", database_url=f"sqlite:///{tmp_path / 'ocm.sqlite3'}",
                     webhook_secret=SECRET, webhook_max_attempts=1, queue=f"ocm-ssrf-{uuid.uuid4().hex[:8]}", **kw)
        migrate(s.db_url)
        return s

    return make


def _job(settings, callback: str) -> str:
    from service.db import SUCCEEDED, Job, new_id, session_scope

    jid = new_id()
    with session_scope(settings.db_url) as s:
        s.add(Job(id=jid, tenant="t", status=SUCCEEDED, inputs={}, callback_url=callback))
    return jid


def _webhook_status(settings, jid):
    from service import jobstore

    return jobstore.get(settings.db_url, jid).webhook_status


def test_delivery_rechecks_a_name_that_now_resolves_to_loopback(store, listener):
    from worker.tasks import _deliver

    settings = store()
    jid = _job(settings, f"http://rebind.example:{listener.port}/hook")
    calls = []
    _deliver(settings, jid, "msg_1", 1, resolver=lambda h, p: calls.append(h) or ["127.0.0.1"])
    assert calls == ["rebind.example"]
    assert _webhook_status(settings, jid) == "refused"
    time.sleep(0.3)
    assert listener.accepted == 0


def test_delivery_connects_to_the_checked_address_only(store, listener):
    from worker.tasks import _deliver

    settings = store(webhook_allow_private=True)
    jid = _job(settings, f"http://hooks.example:{listener.port}/hook")
    calls = []
    _deliver(settings, jid, "msg_2", 1, resolver=lambda h, p: calls.append(h) or ["127.0.0.1"])
    assert calls == ["hooks.example"]  # one lookup: the client connects to the checked address
    assert _webhook_status(settings, jid) == "delivered"
    assert listener.accepted == 1
    head = listener.requests[0].decode("latin-1").lower()
    assert head.startswith("post /hook ") and f"host: hooks.example:{listener.port}\r\n" in head


def test_a_stored_url_with_crlf_does_not_crash_delivery(store, listener):
    from worker.tasks import _deliver

    settings = store(webhook_allow_private=True)
    jid = _job(settings, f"http://127.0.0.1:{listener.port}/hook\r\nX-Injected: 1")
    _deliver(settings, jid, "msg_3", 1, resolver=_no_lookup)
    assert _webhook_status(settings, jid) == "refused"
    assert listener.accepted == 0


def test_redirects_are_not_followed(store):
    from worker.tasks import _deliver

    target = Listener()
    redirector = Listener(reply=(f"HTTP/1.1 302 Found\r\nLocation: http://127.0.0.1:{target.port}/x\r\n"
                                 "Content-Length: 0\r\nConnection: close\r\n\r\n").encode())
    try:
        settings = store(webhook_allow_private=True)
        jid = _job(settings, f"http://127.0.0.1:{redirector.port}/hook")
        _deliver(settings, jid, "msg_4", 1)
        assert redirector.accepted == 1
        assert _webhook_status(settings, jid) == "failed"  # a 302 is not a 2xx; one attempt allowed here
        time.sleep(0.3)
        assert target.accepted == 0
    finally:
        target.close()
        redirector.close()
