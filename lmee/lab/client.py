"""The queue commands' two transports (one API, two ways to reach it, as bluesky's queue
server has it): :class:`LocalQueue` on the queue's database, :class:`RemoteQueue` on an
``lmee serve`` (``lmee queue --server URL --token-file FILE …``). Both take and return the
same documents, so ``lmee queue list|status|history`` print the same lines either way."""

from __future__ import annotations

import json
import os
from pathlib import Path

from lmee.errors import InputError

SERVER_ENV, TOKEN_FILE_ENV = "LMEE_SERVER", "LMEE_TOKEN_FILE"


class LocalQueue:
    """The queue's database itself."""

    def __init__(self, queue):
        self.q = queue

    def close(self) -> None:
        self.q.close()

    def add(self, path: str, sets: list[str], adaptive: dict | None, name, on_failure, retries) -> int:
        """Queue the campaign file at ``path`` (``--set`` overrides, ``adaptive`` settings),
        validated first."""
        from lmee.lab.cli import campaign_from_file, check_adaptive

        config, overrides = campaign_from_file(path, sets, adaptive)
        check_adaptive(config, path)
        return self.q.add(config, str(Path(path).resolve()), overrides, name=name, on_failure=on_failure,
                          retries=retries)

    def items(self, rigs=None) -> list[dict]:
        return [i.as_dict() for i in self.q.items(rigs=rigs)]

    def remove(self, item_id: int) -> None:
        self.q.remove(item_id)

    def move(self, item_id: int, to: int) -> None:
        self.q.move(item_id, to)

    def control(self, action: str, item=None, rigs=None) -> int:
        """The request made; returns how many workers are alive to act on it."""
        self.q.control(action, item, rigs)
        return len([w for w in self.q.workers() if w["alive"]])

    def status(self) -> dict:
        from lmee.lab.worker import status_of
        return status_of(self.q)

    def history(self) -> list[dict]:
        return self.q.history()


class RemoteQueue:
    """An ``lmee serve`` over HTTP(S), with a token (a file holding it, as an SSH key is)."""

    def __init__(self, server: str, token_file: str | None, timeout: float = 30.0):
        import httpx

        if not token_file:
            raise InputError(f"--server {server}: give --token-file FILE (or ${TOKEN_FILE_ENV}), the file holding "
                             "a token from lmee tokens add")
        try:
            token = Path(token_file).read_text().strip()
        except OSError as exc:
            raise InputError(f"--token-file {token_file}: cannot read it ({exc.strerror or exc})") from None
        self.server = server.rstrip("/")
        self.http = httpx.Client(base_url=self.server, timeout=timeout,
                                 headers={"Authorization": f"Bearer {token}"})

    def close(self) -> None:
        self.http.close()

    def _call(self, method: str, path: str, **kw):
        import httpx

        try:
            r = self.http.request(method, "/api/v1" + path, **kw)
        except httpx.HTTPError as exc:
            raise InputError(f"{self.server}: cannot reach the lab service ({exc})") from None
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text[:200]
            raise InputError(f"{self.server}: {r.status_code} {detail}")
        return r.json()

    def add(self, path: str, sets: list[str], adaptive: dict | None, name, on_failure, retries) -> int:
        """The campaign file sent as it is, with its overrides: the server validates it as
        ``lmee queue add`` does (paths in it are the server's)."""
        from lmee.config import load_yaml

        body = {"campaign": load_yaml(Path(path), "campaign config"), "set": list(sets), "adaptive": adaptive,
                "name": name, "on_failure": on_failure, "retries": retries}
        return int(self._call("POST", "/queue", content=json.dumps(body),
                              headers={"Content-Type": "application/json"})["id"])

    def items(self, rigs=None) -> list[dict]:
        return self._call("GET", "/queue", params=[("rig", r) for r in rigs or ()])

    def remove(self, item_id: int) -> None:
        self._call("DELETE", f"/queue/{item_id}")

    def move(self, item_id: int, to: int) -> None:
        self._call("POST", f"/queue/{item_id}/move", params={"to": to})

    def control(self, action: str, item=None, rigs=None) -> int:
        if action == "abort":
            ids = [item] if item is not None else [i["id"] for i in self.items() if i["status"] == "running"]
            out = [self._call("POST", f"/queue/{i}/abort") for i in ids]
            return min((o["workers_alive"] for o in out), default=1)
        out = [self._call("POST", f"/rigs/{r}/{action}") for r in (rigs or ["*"])]
        return min(o["workers_alive"] for o in out)

    def status(self) -> dict:
        return self._call("GET", "/status")

    def history(self) -> list[dict]:
        return self._call("GET", "/history")


def transport(args, open_queue):
    """The queue commands' transport: ``--server`` (or ``$LMEE_SERVER``) a :class:`RemoteQueue`,
    else the database by ``open_queue()``."""
    server = getattr(args, "server", None) or os.environ.get(SERVER_ENV)
    if server:
        return RemoteQueue(server, getattr(args, "token_file", None) or os.environ.get(TOKEN_FILE_ENV))
    return LocalQueue(open_queue())
