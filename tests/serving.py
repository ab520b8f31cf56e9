"""Helpers for the lab service's tests: a real uvicorn on 127.0.0.1 (an ephemeral port) in a
thread of the test, and tokens of every kind on a queue."""

from __future__ import annotations

import threading
import time

from lmee.lab.queue import Queue
from lmee.lab.server import listening_socket, uvicorn_server


class ServerThread:
    """``app`` served by uvicorn on 127.0.0.1:<free port> until :meth:`stop` (bounded waits)."""

    def __init__(self, app):
        self.sock = listening_socket("127.0.0.1", 0)                  # lmee serve's own socket and server
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        self.server = uvicorn_server(app, shutdown_s=1)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> "ServerThread":
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(10)


def tokens_of_every_kind(queue_path, repo) -> dict[str, str]:
    """A token per scope, one restricted to rig sim, and an expired, a revoked and a malformed
    one: name → token."""
    with Queue(queue_path, repo=repo) as q:
        out = {s: q.add_token(s, s) for s in ("read", "queue", "operate", "admin")}
        out["sim-only"] = q.add_token("sim-only", "operate", rigs=["sim"])
        out["expired"] = q.add_token("expired", "admin", expires_days=0.5 / 86400)
        out["revoked"] = q.add_token("revoked", "admin")
        q.revoke_token("revoked")
    out["wrong"] = "lmee_00000000_" + "x" * 43
    time.sleep(0.6)                                  # the expired one past its half second
    return out
