"""The live view: a Foxglove WebSocket server (the official ``foxglove-sdk``) as a
subscriber of the runner, publishing :mod:`lmee.view`'s channels while the hand moves.

The runner hands each document to the view's bounded queue (the oldest dropped when full)
and goes on; the view's own thread measures frames and publishes. The SDK keeps a bounded backlog per client
(``message_backlog_size``) and drops the oldest for a client that does not read, so a slow
or stalled viewer never slows the run. Default address 127.0.0.1:8765; any other only when
given (``--live HOST:PORT``).
"""

from __future__ import annotations

import logging

from hardware.runner import Subscriber

log = logging.getLogger(__name__)

__all__ = ["LiveView", "parse_address"]


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); the host defaults to 127.0.0.1 (never all interfaces)."""
    from lmee.errors import InputError

    host, sep, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise InputError(f"--live {text!r}: expected [HOST:]PORT, e.g. 127.0.0.1:8765") from None
    if not 0 <= p <= 65535:
        raise InputError(f"--live {text!r}: port {p} is out of range")
    return (host if sep and host else "127.0.0.1"), p


class LiveView(Subscriber):
    """A runner subscriber serving the live view (``view.port`` is the bound port). The runner
    calls it from its own thread through a bounded queue (``queue_size``, the oldest dropped
    when full), so measuring and publishing never delay a move."""

    name = "live-view"
    queue_size = 256
    kinds = frozenset({"start", "metadata", "calibration_frame", "joint_command", "joint_state", "frame", "event",
                       "progress", "status", "end"})       # not CAN frames, not settled

    def __init__(self, params, host: str = "127.0.0.1", port: int = 8765, max_image_hz: float = 10.0,
                 client_backlog: int = 64, max_pose_hz: float | None = 20.0, settings=None):
        import foxglove

        from lmee.view import ViewPublisher

        self.context = foxglove.Context()
        self.server = foxglove.start_server(name="lmee", host=host, port=port, context=self.context,
                                            message_backlog_size=client_backlog)
        self.publisher = ViewPublisher(self.context, params, settings=settings, max_image_hz=max_image_hz,
                                       max_pose_hz=max_pose_hz)
        log.info("live view on ws://%s:%d (open it in Foxglove: Open connection, Foxglove WebSocket)", host,
                 self.port)

    @property
    def port(self) -> int:
        return int(self.server.port)

    def __call__(self, doc) -> None:
        try:
            self.publisher.handle(doc.kind, doc.t_ns, doc.data)
        except Exception:                            # the view must never take the run down
            log.exception("live view: could not publish a %s document", doc.kind)

    def close(self, timeout: float = 10.0) -> None:
        self.server.stop()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
