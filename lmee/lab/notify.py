"""Notifications when a queue item ends or a run stays suspended: email (SMTP), an HTTP
webhook (a JSON POST), a local command (the facts in environment variables).

A notification that fails is logged and returned as failed; it never fails the item. The
SMTP password is read from the environment variable the settings name, never stored.
"""

from __future__ import annotations

import json
import logging
import os
import smtplib
import subprocess
import urllib.request
from dataclasses import dataclass, field
from email.message import EmailMessage

log = logging.getLogger(__name__)

__all__ = ["NotifySettings", "notify", "message_text"]


@dataclass(frozen=True)
class NotifySettings:
    """Where messages go (``lmee queue notify ...`` or ``config/lab.yaml``'s ``notify``)."""

    email_to: tuple = ()                 # recipients; empty: no email
    email_from: str = "lmee@localhost"
    smtp_host: str = "localhost"
    smtp_port: int = 25
    smtp_starttls: bool = False
    smtp_user: str | None = None
    smtp_password_env: str | None = None     # the name of the variable holding the password
    webhook: str | None = None
    command: str | None = None
    suspended_after_s: float = 300.0     # a suspension longer than this sends a message too
    timeout_s: float = 10.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.email_to, str):
            object.__setattr__(self, "email_to", tuple(a.strip() for a in self.email_to.split(",") if a.strip()))
        if self.webhook and not self.webhook.startswith(("http://", "https://")):
            raise ValueError(f"notify.webhook must be an http(s) URL, got {self.webhook!r}")


def message_text(event: dict) -> tuple[str, str]:
    """(subject, body) of a notification for an event dict (item, name, status, ...)."""
    subject = f"lmee: {event.get('name', '?')} {event.get('status', '?')}"
    lines = [f"{k}: {v}" for k, v in event.items() if v not in (None, "", [])]
    return subject, "\n".join(lines) + "\n"


def notify(settings: NotifySettings, event: dict) -> list[tuple[str, bool, str]]:
    """Send ``event`` on every configured channel; [(channel, ok, detail)]."""
    out = []
    subject, body = message_text(event)
    if settings.email_to:
        try:
            msg = EmailMessage()
            msg["Subject"], msg["From"], msg["To"] = subject, settings.email_from, ", ".join(settings.email_to)
            msg.set_content(body)
            with smtplib.SMTP(settings.smtp_host, settings.smtp_port, timeout=settings.timeout_s) as s:
                if settings.smtp_starttls:
                    s.starttls()
                if settings.smtp_user:
                    s.login(settings.smtp_user, os.environ.get(settings.smtp_password_env or "", ""))
                s.send_message(msg)
            out.append(("email", True, f"to {', '.join(settings.email_to)}"))
        except (OSError, smtplib.SMTPException) as exc:
            out.append(("email", False, f"{type(exc).__name__}: {exc}"))
    if settings.webhook:
        try:
            req = urllib.request.Request(settings.webhook, data=json.dumps(event).encode(), method="POST",
                                         headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(req, timeout=settings.timeout_s) as r:
                out.append(("webhook", 200 <= r.status < 300, f"HTTP {r.status}"))
        except OSError as exc:
            out.append(("webhook", False, f"{type(exc).__name__}: {exc}"))
    if settings.command:
        env = {**os.environ, **{f"LMEE_{k.upper()}": (json.dumps(v) if isinstance(v, (list, dict)) else str(v))
                                for k, v in event.items() if v is not None}}
        try:
            p = subprocess.run(settings.command, shell=True, env=env, stdin=subprocess.DEVNULL,
                               capture_output=True, text=True, timeout=settings.timeout_s)
            out.append(("command", p.returncode == 0, f"exit {p.returncode}"))
        except (OSError, subprocess.TimeoutExpired) as exc:
            out.append(("command", False, f"{type(exc).__name__}: {exc}"))
    for channel, ok, detail in out:
        (log.info if ok else log.warning)("notification by %s %s: %s", channel, "sent" if ok else "FAILED", detail)
    return out
