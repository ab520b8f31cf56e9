"""The dashboard in a real browser, and the run untouched by its watchers (issue 40): Debian's
Chromium driven by Playwright for Python, against `lmee serve` and a worker, each in its own
process, on a simulated rig. Sign in with a token; upload a campaign and let it run while 50
clients follow the event stream and five poll the status (then: no frame dropped, no fault,
the poses of the same run recorded with nobody watching); upload another, watch its progress
bar move (the page not reloaded), abort it, find it in the history with the token's name; a
read token's pages offer nothing that changes anything. On CI (LMEE_REQUIRE_CHROMIUM=1, set by
.ci/run) a missing browser fails instead of skipping."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pandas as pd
import pytest
import yaml
from queue_helpers import queue_env, sim_rig_file

from lmee.lab.queue import Queue

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# as the machine's notes say: no sandbox as root, and no background connections (refused here)
WATCHERS, POLLERS = 50, 5
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


def _browser_missing() -> str | None:
    if not Path(CHROMIUM).exists():
        return "no chromium here (ci/chromium-install.sh installs Debian's)"
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    return None


class Watchers:
    """WATCHERS clients on the event stream and POLLERS polling the status, in threads, each
    keeping the steps it saw."""

    def __init__(self, url: str, token: str):
        self.url, self.headers, self.stop = url, {"Authorization": f"Bearer {token}"}, threading.Event()
        self.steps = [set() for _ in range(WATCHERS)]
        self.polls, self.errors = [0] * POLLERS, []
        self.threads = [threading.Thread(target=self._watch, args=(i,), daemon=True) for i in range(WATCHERS)]
        self.threads += [threading.Thread(target=self._poll, args=(i,), daemon=True) for i in range(POLLERS)]

    def _watch(self, i):
        try:
            with httpx.Client(base_url=self.url, timeout=60, headers=self.headers) as c, \
                    c.stream("GET", "/api/v1/events") as r:
                lines = r.iter_lines()
                for line in lines:
                    if self.stop.is_set():
                        return
                    if line == "event: status":
                        for x in json.loads(next(lines)[6:])["rigs"]:
                            if x["current"] and x["current"].get("run"):
                                self.steps[i].add((x["current"]["item"], x["current"]["run"]["step"]))
        except Exception as exc:             # noqa: BLE001 - said in the test's assertion
            if not self.stop.is_set():
                self.errors.append(repr(exc))

    def _poll(self, i):
        with httpx.Client(base_url=self.url, timeout=60, headers=self.headers) as c:
            while not self.stop.is_set():
                if c.get("/api/v1/status").status_code != 200:
                    self.errors.append("status not 200")
                self.polls[i] += 1
                time.sleep(0.05)

    def __enter__(self):
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for t in self.threads:
            t.join(5)


@pytest.mark.slow
@pytest.mark.xdist_group("heavy-rigs")        # one at a time (tests/conftest.py)
def test_sign_in_upload_watch_abort_and_a_read_token_sees_no_buttons_and_watchers_change_nothing(tmp_path):
    why = _browser_missing()
    if why:
        if os.environ.get("LMEE_REQUIRE_CHROMIUM"):
            pytest.fail(f"LMEE_REQUIRE_CHROMIUM is set but {why}")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    d = tmp_path
    env = queue_env(d)
    rig = sim_rig_file(d, "sim-web", f"lmee-web-{os.getpid()}")        # a sim rig of its own bus and rig lock
    # slow enough to see its bar move; no bad frames (a frame dropped would be the watchers' doing)
    rig_set = {"sim.speed": 6, "sim.seed": 3, "sim.bad_frame_rate": 0}
    campaign = d / "watched.yaml"
    campaign.write_text(yaml.safe_dump({"campaign": "watched", "results": str(d / "results"), "analysis": False,
                                        "rig": "lab", "rig_config": str(rig), "grasp_angles_deg": [2.4],
                                        "repetitions": 1, "protocol_step_deg": 0.5, "frame_every_steps": 4,
                                        "rig_set": rig_set}))
    (d / "results").mkdir()
    with Queue(d / "q.sqlite", repo=REPO) as q:
        ada, reader = q.add_token("ada", "operate"), q.add_token("reader", "read")
    procs = []
    try:
        serve = subprocess.Popen([sys.executable, "-m", "lmee.cli", "serve", "--port", "0", "--results",
                                  str(d / "results"), "--catalog", f"sqlite:///{d / 'catalog.sqlite'}"],
                                 env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True)
        procs.append(serve)
        line = serve.stdout.readline()                       # lmee serve: http://127.0.0.1:PORT/ (...)
        assert line.startswith("lmee serve: http://127.0.0.1:"), line
        url = line.split()[2].rstrip("/")
        procs.append(subprocess.Popen([sys.executable, "-m", "lmee.cli", "queue", "run", "--rig", "sim-web",
                                       "--no-rig-check", "--workdir", str(d / "wd")], env=env,
                                      stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page()
            page.set_default_timeout(30_000)
            problems = []
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.goto(url + "/")
            assert page.url.endswith("/login")
            page.fill("#token", ada)
            page.click("button[type=submit]")
            page.wait_for_url(url + "/")
            assert page.inner_text("#token-name") == "ada"
            # the campaign, uploaded; its bar moves on the page (not reloaded) while 55 clients watch too
            page.evaluate("window.__notReloaded = true")
            with Watchers(url, reader) as w:
                page.set_input_files("#upload input[type=file]", str(campaign))
                page.fill("#upload input[name=name]", "watched-by-ada")
                page.click("#upload button[type=submit]")
                bar = '[data-rig="sim-web"] progress'
                page.wait_for_selector(bar)
                seen = set()
                deadline = time.monotonic() + 90
                # the bar moves (three values at least), and the run goes a third of its way
                while (len(seen) < 3 or max(seen) < 190) and time.monotonic() < deadline:
                    v = page.get_attribute(bar, "value") if page.query_selector(bar) else None
                    if v not in (None, "0"):
                        seen.add(int(v))
                    time.sleep(0.1)
            assert len(seen) >= 3 and page.evaluate("window.__notReloaded === true"), seen
            assert not w.errors, w.errors[:3]
            assert min(len(s) for s in w.steps) >= 3 and min(w.polls) > 10, (w.steps[:2], w.polls)
            total = int(page.get_attribute(bar, "max"))
            assert max(seen) < total                                    # still running: abort it
            page.click('[data-rig="sim-web"] button[data-action=abort]')
            page.goto(url + "/history")
            row = page.wait_for_selector("#history tr.aborted")
            text = row.inner_text()
            assert "watched-by-ada" in text and "ada (token)" in text and "asked by ada (token)" in text, text
            # the read token: the same pages without a control
            ctx = browser.new_context()
            reader_page = ctx.new_page()
            reader_page.goto(url + "/login")
            reader_page.fill("#token", reader)
            reader_page.click("button[type=submit]")
            reader_page.wait_for_url(url + "/")
            for path in ("/", "/history", "/runs"):
                reader_page.goto(url + path)
                actions = reader_page.eval_on_selector_all("button[data-action]", "bs => bs.map(b => b.dataset.action)")
                assert actions == ["logout"], (path, actions)
                assert reader_page.query_selector("#upload") is None
            assert not [p for p in problems if "Content Security Policy" in p], problems
            browser.close()
        with Queue(d / "q.sqlite", repo=REPO) as q:
            h = q.history()
        assert [a["status"] for a in h] == ["aborted"] and h[0]["asked_by"] == "ada (token)"
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
    # the watched run, up to its abort: no frame dropped, no fault, the poses of the same run
    # recorded with nobody watching (in this process, on a bus of its own, at the sim's full speed)
    from hardware.rig import load_rig_config, run_protocol
    from lmee.runfile import RunReader
    from lmee.vision.extract import extract_poses

    run = d / "results" / "watched" / "runs" / "g2.4deg_r1.failed.mcap"
    events = [m.data for m in RunReader(run).messages(["/rig/event"])]
    kinds = [e["kind"] for e in events]
    assert "frame_dropped" not in kinds and "fault" not in kinds, kinds
    assert kinds[-1] == "run_failed" and "SIGTERM" in events[-1]["message"]          # the abort, nothing else
    cfg = load_rig_config("sim", overrides={**rig_set, "sim.speed": 200, "camera.frame_every_steps": 4,
                                            "can.channel": f"lmee-unwatched-{os.getpid()}"})
    alone = run_protocol(cfg, d / "alone.mcap", 2.4, step_deg=0.5)
    a, w = extract_poses(alone.path).table, extract_poses(run).table
    cols = ["op", "cycle", "theta_r_deg", "theta_l_deg", "ok"]
    assert 40 < len(w) < len(a)
    a = a.iloc[:len(w)].reset_index(drop=True)
    pd.testing.assert_frame_equal(a[cols], w[cols], check_dtype=False)
    diff = (a[["x_mm", "y_mm", "theta_obj_deg"]] - w[["x_mm", "y_mm", "theta_obj_deg"]]).abs().max()
    assert (diff < [0.02, 0.02, 0.05]).all(), diff
