"""The test helper tests/tcp_proxy.py: bytes cross both ways, a cut closes the link and
refuses new connections for its duration, then lets them through again (loopback only)."""

from __future__ import annotations

import socket
import threading
import time

from tcp_proxy import TcpProxy


def _echo_server() -> tuple[socket.socket, int]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)

    def serve() -> None:
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            threading.Thread(target=_echo, args=(c,), daemon=True).start()

    threading.Thread(target=serve, daemon=True).start()
    return srv, int(srv.getsockname()[1])


def _echo(c: socket.socket) -> None:
    with c:
        while data := c.recv(4096):
            c.sendall(data)


def _roundtrip(port: int) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=2.0) as s:
        s.sendall(b"ping")
        return s.recv(4096)


def test_bytes_cross_a_cut_closes_and_refuses_then_the_link_returns() -> None:
    srv, target = _echo_server()
    proxy = TcpProxy(target)
    try:
        assert _roundtrip(proxy.port) == b"ping"
        s = socket.create_connection(("127.0.0.1", proxy.port), timeout=2.0)
        s.sendall(b"a")
        assert s.recv(16) == b"a"
        proxy.cut(1.0)
        assert s.recv(16) == b""  # closed by the cut
        s.close()
        assert proxy.is_cut
        try:
            got = _roundtrip(proxy.port)
        except OSError:
            got = b""
        assert got == b"" and proxy.refused >= 1
        time.sleep(1.1)
        assert not proxy.is_cut and _roundtrip(proxy.port) == b"ping"
        assert proxy.cuts == 1 and proxy.accepted >= 3
    finally:
        proxy.close()
        srv.close()
