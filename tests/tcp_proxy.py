"""A TCP proxy on loopback owned by a test: a process connects to the proxy's port instead of
its router's, and `cut(seconds)` breaks that link (its connections closed, new ones refused
for that long) without network namespaces. What crosses is not looked at.

    proxy = TcpProxy(router_port)          # listens on a free port of 127.0.0.1
    rover connects to tcp/127.0.0.1:{proxy.port}
    proxy.cut(5.0)                         # the link is down for 5 s, then lets them through
    proxy.close()

A connection is accepted and closed at once while the link is cut (the peer sees a reset
link, as when a Wi-Fi drops, and retries on its own). Threads: one accepting, two per
connection (one each way); everything is ended by `close()`."""

from __future__ import annotations

import contextlib
import socket
import threading
import time


class TcpProxy:
    """Forwards connections to 127.0.0.1:`target_port` from 127.0.0.1:`port` (free unless
    given); counts `accepted`, `refused` (while cut) and `cuts`."""

    def __init__(self, target_port: int, port: int = 0) -> None:
        self.target_port = target_port
        self._lsock = socket.socket()
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._lsock.bind(("127.0.0.1", port))
        self._lsock.listen(64)
        self._lsock.settimeout(0.2)
        self.port = int(self._lsock.getsockname()[1])
        self._mx = threading.Lock()
        self._conns: list[tuple[socket.socket, socket.socket]] = []
        self._cut_until = 0.0
        self._closed = threading.Event()
        self.accepted = self.refused = self.cuts = 0
        self._thread = threading.Thread(target=self._accept, name=f"proxy-{self.port}", daemon=True)
        self._thread.start()

    @property
    def is_cut(self) -> bool:
        """Whether the link is cut now."""
        return time.monotonic() < self._cut_until

    def cut(self, seconds: float) -> None:
        """Close every proxied connection now and refuse new ones for `seconds`."""
        with self._mx:
            self._cut_until = time.monotonic() + seconds
            conns, self._conns = self._conns, []
            self.cuts += 1
        for a, b in conns:
            _kill(a)
            _kill(b)

    def close(self) -> None:
        """Stop accepting and close every connection."""
        self._closed.set()
        self.cut(0.0)
        self._thread.join(5)
        self._lsock.close()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                c, _addr = self._lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self.is_cut or self._closed.is_set():
                self.refused += 1
                _kill(c)
                continue
            try:
                up = socket.create_connection(("127.0.0.1", self.target_port), timeout=2.0)
                up.settimeout(None)
            except OSError:  # the target is down (a router restarting): as a refusal
                self.refused += 1
                _kill(c)
                continue
            c.settimeout(None)
            for s in (c, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._mx:
                self._conns.append((c, up))
            self.accepted += 1
            for src, dst in ((c, up), (up, c)):
                threading.Thread(target=self._pump, args=(src, dst, c, up), daemon=True).start()

    def _pump(
        self, src: socket.socket, dst: socket.socket, a: socket.socket, b: socket.socket
    ) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        # one side ended: so does the other
        with self._mx, contextlib.suppress(ValueError):
            self._conns.remove((a, b))
        _kill(a)
        _kill(b)


def _kill(s: socket.socket) -> None:
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()
