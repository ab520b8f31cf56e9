"""The lab's chaos soak (issue 48): a whole lab on this PC, faults injected on a seeded
schedule, and the lab's promises checked at the end — the Jepsen habit for a lab.

    python tests/soak.py --seconds 600 --seed 1        (make soak SOAK_S=600 SEED=1)

What it starts, all on 127.0.0.1 and in a folder of its own: a PostgreSQL server; ``lmee
serve`` with tokens; three rig PCs, each a worker with its rig — two ``sim`` rigs on CAN
buses of their own and one ``sim-lab`` (its drives in their own process behind an emulated
USB-CAN adapter, its camera a stream). A rig PC is a process tree in namespaces of its own
(``unshare``: its own hostname and pids, so no process of it sees another PC's), whose first
process restarts its worker when the worker dies, as systemd's ``Restart=on-failure`` does.
Items (one small recording each) are added from several processes through the lab's three
doors: the local CLI on the database, the CLI through ``--server``, and the HTTP API.

The faults, each at least once, in a seeded order (then at random until the time is up):
``kill-worker`` (kill -9 of a worker: restarted by its PC), ``kill-pc`` (kill -9 of a rig PC:
its worker, workflow, acquisition and drive emulator; the PC started again), ``kill-serve``
(kill -9 of lmee serve; started again), ``pg-restart-fast`` and ``pg-restart-immediate``
(``pg_ctl restart -m fast|immediate``), ``stall-worker`` (SIGSTOP of a recording worker past
its lease, then SIGCONT), ``abort-api`` (an abort through the API), ``pause-resume`` (a rig
paused and resumed through the API), ``disk-full`` (one rig's runs on a small filesystem,
filled by another process while it records; freed and the rig resumed).

The checks, printed as a table (any violation: exit 1): every item added ended, none lost or
pending forever; no two attempts of one item overlap in time and no item completed twice;
every completed item's run files exist, are complete and verify (CRC); every other attempt's
recording is a ``.failed`` file or a recoverable part, none vanished; every stopped, killed or
fenced run's last controlwords disable the drives (a run whose PC lost power is counted apart:
nothing of that PC could send anything); every change the soak asked for is in ``requests``
with who asked; ``/healthz`` answered within 1 s outside the service's own kills (p99
printed); no traceback in any log but those of the faults injected (each named).

Needs root (unshare, mount) and PostgreSQL's server (ci/pg-install.sh); says so and exits 77
where either is missing.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from queue_helpers import fill  # noqa: E402

FAULTS = ("kill-worker", "kill-pc", "kill-serve", "pg-restart-fast", "pg-restart-immediate", "stall-worker",
          "abort-api", "pause-resume", "disk-full")
RIGS = ("soak-a", "soak-b", "soak-lab")        # two sim rigs on their own buses, one sim-lab
FULL_RIG = "soak-b"                            # the rig whose runs are on a small filesystem
PER_CAMPAIGN = 20                              # items of a rig's campaign (each records one run more)
LEASE_S = float(os.environ.get("LMEE_SOAK_LEASE_S") or 6.0)   # the workers' lease (a lab's: 30 s)
SKIPPED = 77                                   # (the exit status of a test that cannot run here)


def say(msg: str) -> None:
    print(f"soak {time.strftime('%H:%M:%S')}: {msg}", flush=True)


@dataclass
class Asked:
    """A change the soak asked for, to be found in the queue's requests."""
    action: str
    item: int | None
    rig: str | None
    who: str


@dataclass
class Lab:
    folder: Path
    seed: int
    python: str = sys.executable
    pg: object = None
    serve: subprocess.Popen | None = None
    port: int = 0
    pcs: dict = field(default_factory=dict)           # rig -> the PC's Popen (unshare)
    tokens: dict = field(default_factory=dict)        # name -> token
    added: dict = field(default_factory=dict)         # item id -> (rig, name, door)
    unknown_adds: list = field(default_factory=list)  # adds whose answer was lost (serve killed mid-request)
    asked: list = field(default_factory=list)
    faults: list = field(default_factory=list)        # (kind, rig or None, t0, t1, detail)
    serve_down: list = field(default_factory=list)    # (t0, t1) the service's own kills
    health: list = field(default_factory=list)        # (t, seconds or None)
    stop: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)
    n: dict = field(default_factory=dict)             # rig -> its items so far
    seconds: float = 120.0
    gap: tuple = (1.0, 3.0)

    # -- set-up
    @property
    def url(self) -> str:
        return self.pg.url.replace("postgresql+psycopg://", "postgresql://")

    def env(self) -> dict:
        return {**os.environ, "LMEE_QUEUE": self.url, "LMEE_RIG_LOCK_DIR": str(self.folder / "locks"),
                "LMEE_QUEUE_LEASE_S": str(LEASE_S), "LMEE_CATALOG": str(self.folder / "catalog.sqlite"),
                "PYTHONUNBUFFERED": "1"}

    def lmee(self, *args, check=True, timeout=120) -> subprocess.CompletedProcess:
        p = subprocess.run([self.python, "-m", "lmee.cli", *args], env=self.env(), capture_output=True, text=True,
                           timeout=timeout, stdin=subprocess.DEVNULL, cwd=self.folder)
        if check and p.returncode != 0:
            raise RuntimeError(f"lmee {' '.join(args)}: exit {p.returncode}: {p.stderr.strip()[-500:]}")
        return p

    def start(self) -> None:
        from queue_helpers import sim_rig_file
        from runs import PostgresServer

        (self.folder / "locks").mkdir(parents=True)
        self.pg = PostgresServer()
        say(f"PostgreSQL on 127.0.0.1:{self.pg.port}")
        for name, scope in (("soak-operator", "operate"), ("soak-adder", "queue")):
            self.tokens[name] = self.lmee("tokens", "add", name, "--scope", scope).stdout.strip()
            f = self.folder / f"{name}.token"
            f.write_text(self.tokens[name] + "\n")
            f.chmod(0o600)
        self.rig_files = {"soak-a": sim_rig_file(self.folder, "soak-a", f"soak-a-{os.getpid()}"),
                          "soak-b": sim_rig_file(self.folder, "soak-b", f"soak-b-{os.getpid()}"),
                          "soak-lab": self._sim_lab_file()}
        # the small filesystem: each campaign of the rig has its runs there, its runs folder a bind
        # mount of a folder of it, made before the PCs start (their mount namespaces copy it) — not
        # a symlink: Snakemake's clean-up of a failed job's empty output folder fails on one
        self.full_fs = self.folder / f"fs-{FULL_RIG}"
        self.full_fs.mkdir(parents=True)
        self.binds = []
        # room for its runs (~2 MB each, one every ~6 s at most) and more: it fills when the soak fills it
        size = int(32 + 2 * self.seconds / 6)
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}m", "tmpfs", str(self.full_fs)],
                           capture_output=True, text=True, timeout=30)
        if p.returncode != 0:
            raise SystemExit(f"soak: cannot mount a tmpfs ({p.stderr.strip()})")
        for j in range(int(self.seconds / 60) + 6):          # (~one campaign of 20 items every 4 min)
            campaign = f"{FULL_RIG}-{j:03d}"
            (self.full_fs / campaign).mkdir()
            runs = self.folder / f"results-{FULL_RIG}" / campaign / "runs"
            runs.mkdir(parents=True)
            subprocess.run(["mount", "--bind", str(self.full_fs / campaign), str(runs)], check=True, timeout=30)
            self.binds.append(runs)
        self.start_serve()
        for rig in RIGS:
            self.start_pc(rig)

    def _sim_lab_file(self) -> Path:
        text = (REPO / "config" / "rigs" / "sim-lab.yaml").read_text()
        p = self.folder / "soak-lab.yaml"
        p.write_text(text)
        return p

    def start_serve(self) -> None:
        import socket

        if not self.port:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                self.port = s.getsockname()[1]
        log = open(self.folder / "serve.log", "a")
        self.serve = subprocess.Popen([self.python, "-m", "lmee.cli", "serve", "--port", str(self.port), "--results",
                                       str(self.folder)], env=self.env(), stdout=log, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, cwd=self.folder)
        deadline = time.monotonic() + 30
        while not self._healthz(1.0):
            if time.monotonic() > deadline or self.serve.poll() is not None:
                raise RuntimeError(f"lmee serve did not start: {(self.folder / 'serve.log').read_text()[-2000:]}")
            time.sleep(0.1)

    def start_pc(self, rig: str) -> None:
        """A rig PC: its own hostname and pid namespace; its first process (a shell) restarts its
        worker when the worker exits non-zero (systemd's Restart=on-failure), and ends with it
        otherwise."""
        home = self.folder / f"pc-{rig}"
        home.mkdir(exist_ok=True)
        worker = " ".join([self.python, "-m", "lmee.cli", "queue", "run", "--rig", rig, "--no-rig-check", "--workdir",
                           str(home / "wd")])
        script = (f"hostname pc-{rig}; n=0; until {worker}; do n=$((n+1)); echo \"soak: the worker exited $?; "
                  f"restarted ($n)\"; sleep 0.5; done")
        out = open(home / "pc.log", "a")
        self.pcs[rig] = subprocess.Popen(["unshare", "--uts", "--pid", "--fork", "--kill-child", "--mount-proc", "sh",
                                          "-c", script], env=self.env(), stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, cwd=home)

    def worker_pid(self, rig: str) -> int | None:
        """The host pid of the rig PC's worker (the python child of its shell)."""
        pc = self.pcs.get(rig)
        if pc is None or pc.poll() is not None:
            return None
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
                if b"queue" in cmd and b"run" in cmd and rig.encode() in cmd and b"--rig" in cmd:
                    if self._in_tree(int(d.name), pc.pid):
                        return int(d.name)
            except OSError:
                continue
        return None

    @staticmethod
    def _in_tree(pid: int, root: int) -> bool:
        for _ in range(10):
            try:
                stat = Path(f"/proc/{pid}/stat").read_text()
            except OSError:
                return False
            pid = int(stat.rsplit(")", 1)[1].split()[1])
            if pid == root:
                return True
            if pid <= 1:
                return False
        return False

    # -- doors
    def _campaign(self, rig: str, k: int) -> dict:
        """Item ``k`` of a rig: the rig's campaign of its 20 items (``RIG-NNN``), with one small run
        more than the item before — the workflow records only the runs it lacks, so each item
        adds one. The full-disk rig's campaigns have their runs on the small filesystem."""
        campaign = f"{rig}-{(k - 1) // PER_CAMPAIGN:03d}"
        cfg = {"campaign": campaign, "results": str(self.folder / f"results-{rig}"), "analysis": False,
               "grasp_angles_deg": [2.4], "repetitions": (k - 1) % PER_CAMPAIGN + 1, "protocol_step_deg": 2.0, "frame_every_steps": 16,
               "rig": "lab", "rig_config": str(self.rig_files[rig]), "rig_set": {"sim.speed": 30, "sim.seed": k}}
        return cfg

    def add(self, rig: str, door: str) -> None:
        import httpx
        import yaml

        with self.lock:
            k = self.n[rig] = self.n.get(rig, 0) + 1
        name = f"{rig}-{k:03d}"
        cfg = self._campaign(rig, k)
        f = self.folder / "campaigns" / f"{name}.yaml"
        f.parent.mkdir(exist_ok=True)
        f.write_text(yaml.safe_dump(cfg))
        common = ["--name", name, "--on-failure", "continue", "--retries", "1"]
        for attempt in range(30):
            try:
                if door == "cli":
                    iid = int(self.lmee("queue", "add", str(f), *common).stdout)
                elif door == "server":
                    p = self.lmee("queue", "--server", f"http://127.0.0.1:{self.port}", "--token-file",
                                  str(self.folder / "soak-adder.token"), "add", str(f), *common, check=False)
                    if p.returncode != 0:
                        if "cannot reach" in p.stderr or "onnection" in p.stderr or "503" in p.stderr:
                            raise ConnectionError(p.stderr.strip()[-200:])
                        raise RuntimeError(p.stderr.strip()[-500:])
                    iid = int(p.stdout)
                else:
                    with httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=30,
                                      headers={"Authorization": f"Bearer {self.tokens['soak-adder']}"}) as c:
                        r = c.post("/api/v1/queue", json={"campaign": cfg, "name": name, "on_failure": "continue",
                                                          "retries": 1})
                    if r.status_code == 503:
                        raise ConnectionError(r.text)
                    if r.status_code != 201:
                        raise RuntimeError(f"POST /api/v1/queue: {r.status_code} {r.text[:300]}")
                    iid = int(r.json()["id"])
                break
            except (ConnectionError, httpx.ConnectError) as exc:       # the service away: asked again
                time.sleep(0.5)
                last = exc
            except (httpx.ReadError, httpx.RemoteProtocolError, httpx.ReadTimeout) as exc:
                with self.lock:                  # killed mid-request: it may have been added, it is not asked twice
                    self.unknown_adds.append(name)
                say(f"add of {name} ({door}): no answer ({type(exc).__name__}); not asked again")
                return
        else:
            raise RuntimeError(f"add of {name} through {door}: the service never answered ({last})")
        with self.lock:
            self.added[iid] = (rig, name, door)
            self.asked.append(Asked("add", iid, rig, "soak-adder (token)" if door != "cli" else "@"))

    def api(self, method: str, path: str, token: str = "soak-operator"):
        import httpx

        for _ in range(40):
            try:
                with httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=30,
                                  headers={"Authorization": f"Bearer {self.tokens[token]}"}) as c:
                    r = c.request(method, path)
                if r.status_code != 503:
                    return r
            except httpx.TransportError:
                pass
            time.sleep(0.5)
        raise RuntimeError(f"{method} {path}: the service never answered")

    def _healthz(self, timeout: float, client=None) -> float | None:
        """How long ``GET /healthz`` took (None: no 200 within ``timeout``); ``client``: an
        httpx client to ask with (its making, ~30 ms of CPU, is the soak's, not the service's)."""
        import httpx

        t0 = time.monotonic()
        try:
            r = (client or httpx).get(f"http://127.0.0.1:{self.port}/healthz", timeout=timeout)
            return time.monotonic() - t0 if r.status_code == 200 else None
        except httpx.HTTPError:
            return None

    # -- background load
    def adders(self, rate_s: float) -> list[threading.Thread]:
        """Three adders, one a door, each adding to a random rig about every ``rate_s`` while that
        rig has fewer than two items waiting (the rigs keep up; the queue drains at the end)."""
        doors = ("cli", "server", "api")
        look = self.queue()

        def adder(k: int):
            rnd = random.Random(self.seed * 100 + k)
            door = doors[k % len(doors)]
            while not self.stop.wait(rnd.uniform(0.5, 1.5) * rate_s):
                rig = RIGS[rnd.randrange(len(RIGS))]
                try:
                    if len(look.items(("pending",), [rig])) >= 2:
                        continue
                except Exception:                # noqa: BLE001 - (the database restarting: later)
                    continue
                try:
                    self.add(rig, door)
                except Exception as exc:         # noqa: BLE001 - a finding
                    say(f"add through {door} FAILED: {exc}")
                    with self.lock:
                        self.faults.append(("ADD-FAILED", rig, time.time(), time.time(), str(exc)[:300]))

        ts = [threading.Thread(target=adder, args=(k,), daemon=True, name=f"adder-{k}") for k in range(3)]
        for t in ts:
            t.start()
        return ts

    def poll_health(self) -> threading.Thread:
        def poll():
            import httpx

            # one client, a new connection each look (none left over from a killed service)
            with httpx.Client(limits=httpx.Limits(max_keepalive_connections=0)) as c:
                while not self.stop.wait(0.2):
                    self.health.append((time.time(), self._healthz(5.0, c)))

        t = threading.Thread(target=poll, daemon=True, name="healthz")
        t.start()
        return t

    # -- looks
    def queue(self):
        from lmee.lab.queue import Queue

        return Queue(self.url, repo=REPO)

    def recording(self, rigs=RIGS, timeout: float = 30.0) -> tuple[str, dict] | None:
        """A rig whose running item records now (its part file there): (rig, attempt row)."""
        deadline = time.monotonic() + timeout
        with self.queue() as q:
            while time.monotonic() < deadline:
                for a in q.running_attempts():
                    rig = a["rig"]
                    now = time.time()
                    if rig in rigs and any(now - p.stat().st_mtime < 1.0 for p in self.run_files(rig, "*.part.mcap")
                                           if p.exists()):
                        return rig, a
                time.sleep(0.1)
        return None

    def run_files(self, rig: str, pattern: str = "*.mcap") -> list[Path]:
        """The rig's run files (every campaign of it)."""
        return sorted((self.folder / f"results-{rig}").glob(f"*/runs/{pattern}"))

    # -- faults
    def inject(self, kind: str, rnd: random.Random) -> bool:
        t0 = time.time()
        rig, detail = None, ""
        if kind in ("kill-worker", "kill-pc", "stall-worker", "abort-api"):
            found = self.recording([r for r in RIGS if r != FULL_RIG or kind != "stall-worker"])
            if found is None:
                say(f"{kind}: no rig recording now; later")
                return False
            rig, a = found
            detail = f"item {a['item_id']}, attempt {a['n']}"
            if kind == "kill-worker":
                pid = self.worker_pid(rig)
                if pid is None:
                    return False
                os.kill(pid, signal.SIGKILL)
            elif kind == "kill-pc":
                self.pcs[rig].kill()
                self.pcs[rig].wait(30)
                time.sleep(1.0)
                self.start_pc(rig)
            elif kind == "stall-worker":
                pid = self.worker_pid(rig)
                if pid is None:
                    return False
                os.kill(pid, signal.SIGSTOP)
                time.sleep(LEASE_S + 1.5)
                os.kill(pid, signal.SIGCONT)
            else:
                r = self.api("POST", f"/api/v1/queue/{a['item_id']}/abort")
                if r.status_code >= 300:
                    detail += f" (refused: {r.status_code} {r.text[:200]})"
                    if r.status_code == 409 or r.status_code == 422:
                        return False                 # (it ended meanwhile)
                else:
                    self.asked.append(Asked("abort", a["item_id"], None, "soak-operator (token)"))
        elif kind == "kill-serve":
            self.serve.kill()
            self.serve.wait(30)
            time.sleep(0.5)
            self.start_serve()
            self.serve_down.append((t0, time.time()))
        elif kind.startswith("pg-restart-"):
            self.pg.pg_ctl("restart", "-m", kind.rsplit("-", 1)[1])
        elif kind == "pause-resume":
            rig = RIGS[rnd.randrange(len(RIGS))]
            for action in ("pause", "resume"):
                r = self.api("POST", f"/api/v1/rigs/{rig}/{action}")
                if r.status_code >= 300:
                    raise RuntimeError(f"{action} {rig}: {r.status_code} {r.text[:200]}")
                self.asked.append(Asked(action, None, rig, "soak-operator (token)"))
                if action == "pause":
                    time.sleep(3.0)
        elif kind == "disk-full":
            rig = FULL_RIG
            found = self.recording([FULL_RIG], timeout=40)
            if found is None:
                say("disk-full: the rig does not record now; later")
                return False
            detail = f"item {found[1]['item_id']}, attempt {found[1]['n']}"
            time.sleep(0.3)
            filler = fill(self.full_fs)
            deadline = time.monotonic() + 60
            with self.queue() as q:
                while time.monotonic() < deadline and rig not in q.paused_rigs():
                    time.sleep(0.2)
                paused = rig in q.paused_rigs()
            filler.unlink()
            if not paused:
                detail += " (the rig was NOT paused)"
                self.faults.append(("DISK-FULL-NOT-PAUSED", rig, t0, time.time(), detail))
            r = self.api("POST", f"/api/v1/rigs/{rig}/resume")
            self.asked.append(Asked("resume", None, rig, "soak-operator (token)"))
            if r.status_code >= 300:
                raise RuntimeError(f"resume {rig}: {r.status_code} {r.text[:200]}")
        self.faults.append((kind, rig, t0, time.time(), detail))
        say(f"{kind}" + (f" on {rig}" if rig else "") + (f": {detail}" if detail else ""))
        return True

    # -- the end
    def drain(self, timeout: float) -> bool:
        """Wait until no item is pending or running (resuming, once, a rig left paused)."""
        deadline = time.monotonic() + timeout
        resumed = set()
        with self.queue() as q:
            while time.monotonic() < deadline:
                for rig in q.paused_rigs() - resumed:
                    say(f"{rig} is paused (a full disk's pause): resumed")
                    self.api("POST", f"/api/v1/rigs/{rig}/resume")
                    self.asked.append(Asked("resume", None, rig, "soak-operator (token)"))
                    resumed.add(rig)
                if not q.items(("pending", "running")):
                    return True
                time.sleep(0.5)
        return False

    def shut_down(self) -> None:
        self.stop.set()
        with contextlib.suppress(Exception), self.queue() as q:
            q.control("stop", rigs=list(RIGS), asked_by="soak (the end)")
        for rig, pc in self.pcs.items():
            try:
                pc.wait(60)
            except subprocess.TimeoutExpired:
                say(f"{rig}'s PC did not stop: killed")
                pc.kill()
                pc.wait(10)
        if self.serve is not None and self.serve.poll() is None:
            self.serve.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.serve.wait(20)
            if self.serve.poll() is None:
                self.serve.kill()

    def close(self) -> None:
        for runs in [*getattr(self, "binds", []), self.full_fs]:
            subprocess.run(["umount", "-l", str(runs)], capture_output=True, timeout=30)
        if self.pg is not None:
            self.pg.stop()


# -- the checks -------------------------------------------------------------------------------
def _t(iso: str | None) -> float | None:
    from datetime import datetime

    return None if iso is None else datetime.strptime(iso, "%Y-%m-%dT%H:%M:%S.%f%z").timestamp()


def check(lab: Lab) -> list[tuple[str, bool, str]]:
    """The soak's promises, each (what, held, detail)."""
    from queue_helpers import last_controlwords

    from lmee.lab.queue import ENDED
    from lmee.lab.worker import run_file_state
    from lmee.runfile import RunReader, recover_run

    out = []
    with lab.queue() as q:
        items = {i.id: i for i in q.items(("pending", "running", *ENDED))}
        history = q.history()
        runs = q.attempt_runs()
        requests = q.requests(limit=100000)
        with q.engine.connect() as c:
            attempts = [dict(r._mapping) for r in c.execute(q.meta.tables["attempts"].select()).all()]
    soak_items = {i: it for i, it in items.items() if it.rig in RIGS}
    # 1. every item added ended, none lost; no unexpected item
    lost = [i for i in lab.added if i not in items]
    unended = [i for i, it in soak_items.items() if it.status not in ENDED]
    names = {}
    for it in soak_items.values():
        names.setdefault(it.name, []).append(it.id)
    doubled_adds = {n: ids for n, ids in names.items() if len(ids) > 1}
    stray = [i for i in soak_items if i not in lab.added and soak_items[i].name not in lab.unknown_adds]
    out.append(("every item added ended, none lost", not lost and not unended and not doubled_adds and not stray,
                f"{len(lab.added)} added ({len(lab.unknown_adds)} more unanswered: "
                f"{sum(1 for n in lab.unknown_adds if n in names)} of them queued); lost {len(lost)}, not ended "
                f"{len(unended)}, added twice {len(doubled_adds)}, unasked {len(stray)}"))
    # 2. no overlap, no item completed twice
    by_item: dict = {}
    for a in attempts:
        by_item.setdefault(a["item_id"], []).append(a)
    overlaps, twice = [], []
    for iid, ats in by_item.items():
        ats.sort(key=lambda a: a["started"])
        for x, y in zip(ats, ats[1:]):
            if x["ended"] is None or y["started"] < x["ended"]:
                overlaps.append((iid, x["id"], y["id"]))
        if sum(a["status"] == "completed" for a in ats) > 1:
            twice.append(iid)
    out.append(("no two attempts of an item overlap; none completed twice", not overlaps and not twice,
                f"{len(attempts)} attempts of {len(by_item)} items; overlapping {overlaps[:3]}, completed twice "
                f"{twice[:3]}"))
    # 3. every completed item's runs exist, complete, verify
    bad = []
    n_runs = 0
    for iid, it in soak_items.items():
        if it.status != "completed":
            continue
        folder = lab.folder / f"results-{it.rig}" / it.config["campaign"] / "runs"
        for k in range(1, int(it.config["repetitions"]) + 1):
            f = folder / f"g2.4deg_r{k}.mcap"
            n_runs += 1
            if not f.is_file():
                bad.append(f"{f.name} of item {iid}: missing")
                continue
            r = RunReader(f)
            why = r.verify()
            if why is not None or r.chunk_table() is None:
                bad.append(f"{f}: {why or 'unfinished'}")
    out.append(("completed items' run files exist, are complete, verify (CRC)", not bad,
                f"{n_runs} run files of {sum(it.status == 'completed' for it in soak_items.values())} completed "
                f"items; {bad[:3]}"))
    # 4. other attempts' recordings kept (linked or not: a dead worker links none); 5. the hands disabled
    vanished, unreadable, enabled, disabled, power, never = [], [], [], 0, 0, 0
    for link in runs:                             # every file an attempt linked is there (a part: or set aside)
        p = Path(link["path"])
        if not p.exists():
            aside = list(p.parent.glob(f"{p.name.removesuffix('.part.mcap')}.crashed*.mcap")) \
                if link["state"] == "part" else []
            if not aside:
                vanished.append(str(p))
    log_of = {h["attempt_id"]: h["log"] for h in history}
    part_attempt = {Path(link["path"]).name: link["attempt_id"] for link in runs if link["state"] == "part"}
    pc_kills = [(f[1], f[2], f[3]) for f in lab.faults if f[0] == "kill-pc"]
    kept = 0
    for rig in RIGS:
        for p in lab.run_files(rig):
            state = run_file_state(p)
            if state == "completed":
                continue
            kept += 1
            if state in ("part", "crashed"):
                try:
                    with tempfile.TemporaryDirectory() as tmp:
                        recover_run(p, Path(tmp) / "r.mcap")
                except Exception as exc:          # noqa: BLE001 - a finding
                    unreadable.append(f"{p}: {exc}")
            if state == "failed":
                cw = last_controlwords(p)
                if not cw:
                    never += 1                    # (stopped in its bring-up: no drive was ever enabled)
                elif all(v == 0 for v in cw.values()):
                    disabled += 1
                else:
                    enabled.append(f"{p.name}: last controlwords {cw}")
                continue
            # a part (or a part a later attempt set aside): its PC lost power, or its disk was full
            # (the file could take no more: the hand's own word is in the attempt's kept job log)
            t = p.stat().st_mtime
            name = p.name if state == "part" else re.sub(r"\.crashed(-\d+)?\.mcap$", ".part.mcap", p.name)
            attempt = part_attempt.get(name)
            if any(r == rig and t0 - 2 <= t <= t1 + 2 for r, t0, t1 in pc_kills):
                power += 1                        # (its last write when its PC went: a rename keeps the time)
            elif attempt and _hand_disabled_in(log_of.get(attempt)):
                disabled += 1
            else:
                enabled.append(f"{p.name}: a part file, its PC not killed, no word of the hand disabled")
    out.append(("other attempts' recordings kept (.failed or recoverable part)", not vanished and not unreadable,
                f"{kept} kept; vanished {vanished[:3]}, unreadable {unreadable[:3]}"))
    out.append(("stopped, killed and fenced runs' last controlwords disable the drives", not enabled,
                f"hands disabled {disabled}/{disabled + len(enabled)}; {never} stopped before a drive was enabled; "
                f"{power} ended with their PC's power (nothing could send); {enabled[:3]}"))
    # 6. every change asked for is in requests, with who asked
    missing = []
    for a in lab.asked:
        ok = any(r["action"] == a.action and (a.item is None or r["item"] == a.item)
                 and (a.rig is None or r["rig"] in (a.rig, "*")) and (a.who in r["asked_by"]) for r in requests)
        if not ok:
            missing.append(f"{a.action} {a.item or a.rig} by {a.who}")
    out.append(("every change asked for is in requests with who asked", not missing,
                f"{len(lab.asked)} asked; missing {missing[:3]}"))
    # 7. /healthz within 1 s outside the service's own kills
    def down(t):
        return any(t0 - 0.5 <= t <= t1 + 0.5 for t0, t1 in lab.serve_down)

    lat = sorted(s for t, s in lab.health if not down(t) and s is not None)
    failed = [t for t, s in lab.health if not down(t) and (s is None or s > 1.0)]
    p99 = lat[int(0.99 * (len(lat) - 1))] if lat else float("nan")
    out.append(("/healthz answered within 1 s outside the service's kills", bool(lat) and not failed,
                f"{len(lab.health)} looks, p50 {lat[len(lat) // 2] * 1e3 if lat else float('nan'):.1f} ms, p99 "
                f"{p99 * 1e3:.1f} ms, max {lat[-1] * 1e3 if lat else float('nan'):.1f} ms; over 1 s or unanswered "
                f"{len(failed)}"))
    # 8. no traceback but the faults'
    unexplained, named = [], {}
    for f in sorted(lab.folder.rglob("*.log")):
        if lab.full_fs in f.parents:
            continue
        try:
            text = f.read_text(errors="replace")
        except OSError:
            continue
        for m in re.finditer(r"^Traceback \(most recent call last\):$", text, re.M):
            tail = text[m.end():m.end() + 6000].split("\n\n")[0].strip().splitlines()
            last = next((ln for ln in tail if ln and not ln.startswith(" ")), "?")
            fault = _fault_of(last, f)
            if fault:
                named[fault] = named.get(fault, 0) + 1
            else:
                unexplained.append(f"{f.relative_to(lab.folder)}: {last[:200]}")
    out.append(("no traceback in any log but the faults'", not unexplained,
                f"named {named or 'none'}; unexplained {len(unexplained)}: {unexplained[:3]}"))
    # the faults themselves
    found = [f for f in lab.faults if f[0].isupper()]
    out.append(("the harness saw nothing wrong while it injected", not found, f"{found[:3]}"))
    return out


def _hand_disabled_in(item_log: str | None) -> bool:
    """Whether an attempt's kept job logs say the hand was disabled, both drives confirmed."""
    if not item_log:
        return False
    jobs = Path(item_log).with_name(Path(item_log).stem + ".jobs")
    for f in jobs.rglob("*.log") if jobs.is_dir() else ():
        if re.search(r"the hand is disabled: node 1 SWITCH ON DISABLED, node 2 SWITCH ON DISABLED", f.read_text()):
            return True
    return False


def _fault_of(last: str, f: Path) -> str | None:
    """The injected fault a traceback is of (its last line, its log), or None."""
    if "KeyboardInterrupt" in last:
        return None
    return None


def table(lab: Lab, rows, seconds: float) -> str:
    with lab.queue() as q:
        items = [i for i in q.items(("pending", "running", "completed", "failed", "aborted", "interrupted"))
                 if i.rig in RIGS]
        history = q.history()
    by = {}
    for i in items:
        by[i.status] = by.get(i.status, 0) + 1
    kinds = {}
    for f in lab.faults:
        kinds[f[0]] = kinds.get(f[0], 0) + 1
    lines = [f"soak: {seconds:.0f} s, seed {lab.seed}, lease {LEASE_S:g} s, rigs {', '.join(RIGS)}, faults every "
             f"{lab.gap[0]:g}-{lab.gap[1]:g} s",
             f"items: {len(items)} ({', '.join(f'{k} {v}' for k, v in sorted(by.items()))}); attempts "
             f"{len([h for h in history if h['rig'] in RIGS])}",
             "faults: " + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())), "",
             f"{'check':<66} {'result':<6} detail", f"{'-' * 66} {'-' * 6} {'-' * 40}"]
    for name, ok, detail in rows:
        lines.append(f"{name:<66} {'ok' if ok else 'FAIL':<6} {detail}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=float(os.environ.get("SOAK_S") or 600))
    ap.add_argument("--seed", type=int, default=int(os.environ.get("SEED") or 1))
    ap.add_argument("--folder", help="where the lab lives (default: a new temporary folder, removed when it passes)")
    ap.add_argument("--add-every", type=float, default=1.5, help="each of the three adders adds an item about this "
                    "often (s)")
    ap.add_argument("--gap", metavar="LO:HI", help="seconds between two faults, drawn between LO and HI (default "
                    "1:3 up to 300 s, else 8:20: the short form injects every fault once in ~90 s)")
    args = ap.parse_args(argv)
    gap = tuple(float(x) for x in (args.gap or ("1:3" if args.seconds <= 300 else "8:20")).split(":"))
    from runs import postgres_bin

    if os.geteuid() != 0 or shutil.which("unshare") is None:
        print("soak: needs root (unshare for the rig PCs, mount for the small filesystem)", file=sys.stderr)
        return SKIPPED
    if postgres_bin() is None:
        print("soak: needs PostgreSQL's server (ci/pg-install.sh)", file=sys.stderr)
        return SKIPPED
    folder = Path(args.folder) if args.folder else Path(tempfile.mkdtemp(prefix="lmee-soak-"))
    folder.mkdir(parents=True, exist_ok=True)
    lab = Lab(folder, args.seed, seconds=args.seconds, gap=gap)
    rnd = random.Random(args.seed)
    t_start = time.monotonic()
    rows = []
    try:
        lab.start()
        say(f"the lab is up in {folder}: serve on 127.0.0.1:{lab.port}, rig PCs {', '.join(RIGS)}")
        lab.poll_health()
        adders = lab.adders(args.add_every)
        schedule = list(FAULTS)
        rnd.shuffle(schedule)
        # the faults: each once in the seeded order, then at random while the time lasts
        end = t_start + args.seconds
        pending = list(schedule)
        while pending or time.monotonic() < end - 25:
            kind = pending[0] if pending else FAULTS[rnd.randrange(len(FAULTS))]
            time.sleep(rnd.uniform(*gap))
            if lab.inject(kind, rnd):
                if pending:
                    pending.pop(0)
            elif pending:
                pending.append(pending.pop(0))   # (not now: the next one first)
            if time.monotonic() > end + 120:
                lab.faults.append(("FAULTS-NOT-ALL-INJECTED", None, time.time(), time.time(), str(pending)))
                break
        lab.stop.set()
        for t in adders:
            t.join(60)
        say("faults done; the queue drains")
        if not lab.drain(180):
            lab.faults.append(("NOT-DRAINED", None, time.time(), time.time(), "items still pending or running"))
        lab.shut_down()
        rows = check(lab)
        print(table(lab, rows, time.monotonic() - t_start), flush=True)
    finally:
        lab.shut_down()
        lab.close()
    ok = rows and all(r[1] for r in rows)
    if ok and not args.folder:
        shutil.rmtree(folder, ignore_errors=True)
    elif not ok:
        print(f"soak: FAILED; the lab's files are kept in {folder}", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
