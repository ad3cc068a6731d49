"""Bind the labelling app and run it: loopback by default, a fresh token per run, printed once."""

from __future__ import annotations

import ipaddress
import secrets
import socket
import threading
from typing import Any

from flora.preferences.label_queue import LabelQueue

DEFAULT_HOST = "127.0.0.1"  # reachable from this machine only; --host opens it to a network on purpose
DEFAULT_PORT = 8765


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def bind(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> socket.socket:
    """A listening TCP socket on (host, port); port 0 picks a free one."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(64)
    return sock


class LabelServer:
    """The app on a bound socket, run by uvicorn (``serve_forever`` blocks; ``start`` runs it in a thread)."""

    def __init__(self, queue: LabelQueue, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, study: str = "",
                 clips: Any = None, token: str | None = None):
        import uvicorn

        from labelling.app import create_app

        self.token = token or secrets.token_urlsafe(24)
        self.sock = bind(host, port)
        self.host, self.port = self.sock.getsockname()[:2]
        app = create_app(queue, self.token, study, clip=clips.clip if clips is not None else None,
                         prefetch=getattr(clips, "prefetch", None))
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        shown = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{shown}:{self.port}/?token={self.token}"

    def serve_forever(self) -> None:
        self.server.run(sockets=[self.sock])

    def start(self) -> "LabelServer":
        self._thread = threading.Thread(target=self.serve_forever, daemon=True, name="flora-label-server")
        self._thread.start()
        while not self.server.started and self._thread.is_alive():
            threading.Event().wait(0.01)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(10)
        self.sock.close()
