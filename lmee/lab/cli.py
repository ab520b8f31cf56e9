"""``lmee queue ...`` and ``lmee schedule ...``: the campaign queue, its worker, schedules."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from pathlib import Path

from lmee.errors import InputError

log = logging.getLogger("lmee")

REPO = Path(__file__).resolve().parents[2]


def campaign_from_file(path: str, sets: list[str], adaptive: dict | None = None) -> tuple[dict, dict]:
    """A campaign file with --set overrides (and ``adaptive`` settings), validated against the
    workflow's schema now (a bad key is refused at ``add``, naming it); returns (config, overrides)."""
    from lmee.config import load_yaml

    return campaign_config(load_yaml(Path(path), "campaign config"), str(path), sets, adaptive)


def campaign_config(data: dict, where: str, sets: list[str] = (), adaptive: dict | None = None) -> tuple[dict, dict]:
    """A campaign's mapping (a file's, or one sent to ``lmee serve``) with --set overrides and
    ``adaptive`` settings, validated as ``lmee queue add`` validates it (errors name ``where``);
    returns (config, overrides)."""
    from lmee.campaign import validate_campaign
    from lmee.config import apply_overrides, load_yaml, yaml_scalar
    from lmee.model.params import parse_overrides

    if not isinstance(data, dict):
        raise InputError(f"{where}: a campaign is a mapping of keys (campaign:, rig:, grasp_angles_deg: ...), "
                         f"not a {type(data).__name__}")
    p = Path(where)
    if adaptive is not None and not {**((data.get("adaptive") or {}).get("targets") or {}),
                                     **(adaptive.get("targets") or {})}:
        raise InputError(f"{where}: an adaptive campaign needs at least one --target KEY=HALF_WIDTH")
    overrides = parse_overrides(list(sets))
    # --set rig_set.KEY=VALUE: one rig setting (its key is dotted itself: rig_set.can.channel=x)
    rig_sets = {k.removeprefix("rig_set."): v for k, v in overrides.items() if k.startswith("rig_set.")}
    merged = apply_overrides(data, {k: v for k, v in overrides.items() if not k.startswith("rig_set.")})
    if rig_sets:
        merged["rig_set"] = {**(merged.get("rig_set") or {}),
                             **{k: yaml_scalar(v, f"rig_set.{k}") for k, v in rig_sets.items()}}
    if adaptive:
        merged["adaptive"] = {**(merged.get("adaptive") or {}), **adaptive}
    # what the workflow will see: config/config.yaml under the item's file (Snakemake merges them)
    base_file = _repo() / "config" / "config.yaml"
    base = load_yaml(base_file, "campaign config", missing_ok=True)
    full = _merge(base, merged)
    validate_campaign(full, _repo() / "workflow" / "schemas" / "config.schema.yaml", where=str(p))
    check_campaign_rig(full, str(p))
    return full, overrides


def check_campaign_rig(full: dict, where: str) -> None:
    """What the worker checks before it runs an item, checked at ``add``: the rig config, every
    ``rig_set`` key, each run's grasp angle against the hand's reach and the joint limits
    (the rig's check, by the entry points ``lmee.campaign_checks``: lmee does not import the
    rig's package). A reanalysis of recorded runs drives no rig: nothing to check."""
    from importlib.metadata import entry_points

    from lmee.campaign import plan_runs
    from lmee.model.params import load_params

    if full.get("archive") is not None:
        return
    params = Path(full.get("params") or "config/hand.yaml")
    if not params.is_absolute():
        params = params if params.exists() else _repo() / params
    hand = load_params(params)
    runs = [(r.grasp_angle_deg, r.rotation_deg) for r in plan_runs(full)]
    for ep in entry_points(group="lmee.campaign_checks"):
        ep.load()(full, runs, hand, _repo(), where)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _repo() -> Path:
    """The workflow's folder: this checkout's, else the current directory (an installed lmee)."""
    return REPO if (REPO / "Snakefile").is_file() else Path.cwd()


def _queue(args):
    from lmee.lab.queue import Queue
    return Queue(args.queue, repo=_repo())


@contextlib.contextmanager
def _ops(args):
    """The queue as the command reaches it: an ``lmee serve`` (``--server``), else its database."""
    from lmee.lab.client import transport

    t = transport(args, lambda: _queue(args))
    try:
        yield t
    finally:
        t.close()


def _iso(t, timezone: str | None = None):
    """A time for people: local time, or in ``timezone`` (a schedule's), with the offset."""
    if t is None:
        return None
    import datetime as dt
    if timezone:
        from lmee.lab.schedule import check_timezone
        return dt.datetime.fromtimestamp(t, check_timezone(timezone)).strftime("%Y-%m-%d %H:%M %Z")
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _print(doc, as_json: bool, lines) -> None:
    if as_json:
        print(json.dumps(doc, indent=1, default=str))
    else:
        for line in lines:
            print(line)


def _adaptive_args(args) -> dict | None:
    """``--adaptive --target K=V ... --max-runs N ...`` as the campaign's ``adaptive`` section."""
    given = {k: v for k, v in (("max_runs", args.max_runs), ("batch", args.batch), ("candidates", args.candidates),
                               ("criterion", args.criterion), ("min_gain", args.min_gain)) if v is not None}
    if not args.adaptive:
        if given or args.target:
            raise InputError("--target, --max-runs, --batch, --candidates, --criterion and --min-gain go with "
                             "--adaptive")
        return None
    targets = {}
    for t in args.target:
        key, _, value = t.partition("=")
        try:
            targets[key] = float(value)
        except ValueError:
            raise InputError(f"--target {t!r}: expected KEY=HALF_WIDTH, e.g. hand.L_mm=0.05") from None
    if targets:
        given["targets"] = targets
    return given


def check_adaptive(config: dict, where: str) -> None:
    """An adaptive campaign names at least one target."""
    if config.get("adaptive") is not None and not (config.get("adaptive") or {}).get("targets"):
        raise InputError(f"{where}: an adaptive campaign needs at least one --target KEY=HALF_WIDTH")


def _cmd_add(args) -> int:
    with _ops(args) as ops:
        print(ops.add(args.campaign, args.set, _adaptive_args(args), args.name, args.on_failure, args.retries))
    return 0


def _cmd_list(args) -> int:
    with _ops(args) as ops:
        items = ops.items(getattr(args, "rig", None) or None)
    _print(items, args.json, [f"{i['id']:>4}  {i['status']:<8} {i['name']:<30} rig {i['rig']}  campaign {i['campaign']}  "
                              f"on failure {i['on_failure']}, retries {i['retries']}, attempts {i['attempts']}"
                              + ("  adaptive" if i["adaptive"] else "")
                              + (f" (the next step of item {i['parent']})" if i["parent"] else "")
                              for i in items] or ["(the queue is empty)"])
    return 0


def _cmd_remove(args) -> int:
    with _ops(args) as ops:
        ops.remove(args.id)
    return 0


def _cmd_move(args) -> int:
    with _ops(args) as ops:
        ops.move(args.id, args.to)
    return 0


def _cmd_control(action):
    """pause, resume, stop (``--rig NAME``: that rig's worker; default every rig) and abort
    (``ITEM``: the worker that runs it, on whatever PC; default every running item): rows in
    the queue, with who asked and when, that the workers act on (:meth:`Queue.control`)."""
    def cmd(args) -> int:
        with _ops(args) as ops:
            alive = ops.control(action, getattr(args, "item", None), getattr(args, "rig", None))
        if not alive and action in ("stop", "abort"):
            log.warning("no worker is running this queue; the request waits for the next one")
        return 0
    return cmd


def _cmd_status(args) -> int:
    with _ops(args) as ops:
        st = ops.status()
    lines = [f"pending items: {st['pending']}" + ("  (the whole queue paused)" if st["paused"] else "")]
    for r in st["rigs"]:
        workers = "; ".join(f"worker on {w['host']} pid {w['pid']} since {_iso(w['since'])}" for w in r["workers"])
        lines.append(f"rig {r['rig']}: {workers or 'no worker'}" + ("  (paused)" if r["paused"] else "")
                     + f"; pending {len(r['pending'])}")
        cur = r["current"]
        if cur:
            lines.append(f"  current: item {cur['item']} ({cur['name']}), since {_iso(cur['since'])}")
            run = cur.get("run")
            if run:
                lines.append(f"  run {run.get('run_id')}: op {run.get('op')} cycle {run.get('cycle')}, step "
                             f"{run.get('step')}/{run.get('total')}" + (f" — SUSPENDED: {run['suspended']}"
                                                                       if run.get("suspended") else ""))
    _print(st, args.json, lines)
    return 0


def _cmd_history(args) -> int:
    with _ops(args) as ops:
        h = ops.history()
    _print(h, args.json, [f"item {a['id']}, attempt {a['attempt']}  {a['status']:<11} {a['name']:<30} rig {a['rig']}  "
                          f"{a['started']} .. "
                          f"{a['ended']}" + (f"  exit {a['exit_code']}" if a["exit_code"] is not None else "")
                          + (f"  failed: {', '.join(a['failed_jobs'])}" if a['failed_jobs'] else "")
                          + (f"  report {a['report']}" if a['report'] else "") + f"  log {a['log']}"
                          + (f"\n      adaptive step {a['adaptive']['step']}: {a['adaptive']['decision']} — "
                             f"{a['adaptive']['reason']}" if a.get("adaptive") else "")
                          for a in h] or ["(no item has ended)"])
    return 0


def _cmd_run(args) -> int:
    from lmee.lab.queue import Queue
    from lmee.lab.worker import Worker

    q = Queue(args.queue, repo=_repo())
    try:
        w = Worker(q, _repo(), notify_settings=_notify_settings(q, args.lab_config), live=args.live,
                   rig_check=not args.no_rig_check, workdir=args.workdir, rigs=args.rig)
        code = w.run(until_empty=args.until_empty)
    finally:
        q.close()
    return code


def _notify_settings(q, lab_config):
    """The queue's notification settings (``lmee queue notify``), else config/lab.yaml's ``notify``."""
    from lmee.config import dataclass_from_section
    from lmee.lab.notify import NotifySettings

    stored = q.flag("notify")
    if stored:
        return dataclass_from_section(NotifySettings, stored, "notify", str(q.path))
    p = Path(lab_config) if lab_config else _repo() / "config" / "lab.yaml"
    if p.is_file():
        from lmee.config import load_yaml
        data = load_yaml(p, "lab config")
        if data.get("notify"):
            return dataclass_from_section(NotifySettings, data["notify"], "notify", str(p))
    return None


def _cmd_notify(args) -> int:
    from lmee.config import dataclass_from_section
    from lmee.lab.notify import NotifySettings

    with _queue(args) as q:
        if args.clear:
            q.set_flag("notify", None)
            return 0
        cur = dict(q.flag("notify") or {})
        for key in ("email_to", "email_from", "smtp_host", "smtp_port", "smtp_user", "smtp_password_env", "webhook",
                    "command", "suspended_after_s"):
            v = getattr(args, "notify_command" if key == "command" else key)
            if v is not None:
                cur[key] = v
        if args.starttls:
            cur["smtp_starttls"] = True
        dataclass_from_section(NotifySettings, cur, "notify", "lmee queue notify")   # refuse a bad value now
        q.set_flag("notify", cur)
        if args.test:
            from lmee.lab.notify import notify
            for channel, ok, detail in notify(dataclass_from_section(NotifySettings, cur, "notify", "x"),
                                              {"name": "test", "status": "test", "message": "lmee queue notify --test"}):
                print(f"{channel}: {'ok' if ok else 'FAILED'} ({detail})")
        else:
            print(json.dumps(cur, indent=1))
    return 0


# -- schedules
def _cmd_schedule_add(args) -> int:
    from lmee.lab.schedule import check_cron, check_timezone, item_name, next_occurrence

    check_cron(args.cron)
    check_timezone(args.timezone)
    item_name(args.name, time.time(), args.timezone)             # a bad template is refused now
    config, overrides = campaign_from_file(args.campaign, args.set)
    with _queue(args) as q:
        sid = q.add_schedule(args.cron, args.timezone, config, str(Path(args.campaign).resolve()), overrides,
                             args.name, args.catchup)
    nxt = next_occurrence(args.cron, args.timezone, time.time())
    print(sid)
    log.info("schedule %d: next %s", sid, _iso(nxt, args.timezone))
    return 0


def _cmd_schedule_list(args) -> int:
    from lmee.lab.schedule import next_occurrence

    with _queue(args) as q:
        rows = q.schedules()
    out = [{"id": s["id"], "cron": s["cron"], "timezone": s["timezone"], "name": s["name"], "source": s["source"],
            "catchup": s["catchup"], "enabled": s["enabled"], "last_fired": _iso(s["last_fired"]),
            "next": _iso(next_occurrence(s["cron"], s["timezone"], time.time()), s["timezone"]) if s["enabled"]
            else None}
           for s in rows]
    _print(out, args.json, [f"{s['id']:>4}  {'on ' if s['enabled'] else 'off'}  {s['cron']:<15} {s['timezone']:<15} "
                            f"{s['name']:<28} next {s['next']}" for s in out] or ["(no schedules)"])
    return 0


def _cmd_schedule_set(field, value):
    def cmd(args) -> int:
        with _queue(args) as q:
            q.update_schedule(args.id, **{field: value})
        return 0
    return cmd


def add_parsers(sub) -> None:
    """`lmee queue`, `lmee schedule`, `lmee serve` and `lmee tokens`."""
    qs, ss, ts = _add_queue_parser(sub), _add_schedule_parser(sub), _add_tokens_parser(sub)
    _add_serve_parser(sub)
    # the group's --queue after the action too (lmee queue list --queue URL), where people type it
    from lmee.cli import group_option_after_actions
    for actions in (qs, ss, ts):
        group_option_after_actions(actions, "--queue", metavar="PATH", help="as before the action")
    for name in REMOTE_ACTIONS:
        group_option_after_actions(_only(qs, name), "--server", metavar="URL", help="as before the action")
        group_option_after_actions(_only(qs, name), "--token-file", metavar="FILE", help="as before the action")


#: the queue's actions that an ``lmee serve`` answers too (``--server``)
REMOTE_ACTIONS = ("add", "list", "status", "history", "remove", "move", "abort", "pause", "resume", "stop")


def _only(actions, name):
    """One action's parser, as a subparsers-like object (for group_option_after_actions)."""
    return type("One", (), {"choices": {name: actions.choices[name]}})()


def _local_only(func):
    """An action that works on the queue's database only (the worker, notifications): an
    explicit --server is refused in one line."""
    def cmd(args) -> int:
        if getattr(args, "server", None):
            raise InputError(f"lmee queue {args.queue_command} works on the queue's database (--queue), not on a "
                             "server: run it on a PC that reaches the database")
        return func(args)
    return cmd


def _add_queue_parser(sub):
    """`lmee queue ACTION`; returns its actions."""
    qp = sub.add_parser("queue", help="the campaign queue and its worker",
                        description="A persistent queue of campaigns that one worker runs on the rig, one at a time.")
    qp.add_argument("--queue", metavar="PATH", help="queue database (default $LMEE_QUEUE, else results/queue.sqlite)")
    qp.add_argument("--server", metavar="URL", help="an lmee serve to talk to instead of the database (default "
                    "$LMEE_SERVER): add, list, status, history, remove, move, abort, pause, resume, stop")
    qp.add_argument("--token-file", metavar="FILE", help="the file holding the token for --server (default "
                    "$LMEE_TOKEN_FILE)")
    qs = qp.add_subparsers(dest="queue_command", required=True, metavar="ACTION")
    _add_queue_add_parser(qs)
    for name, helptext in (("list", "pending and running items, in order"),
                           ("status", "the worker, the current item, its run, operation, step/total"),
                           ("history", "every ended item (attempt) and how it ended")):
        p = qs.add_parser(name, help=helptext)
        p.add_argument("--json", action="store_true", help="one JSON document (fields: docs/how-to/lab-queue.md)")
        if name == "list":
            p.add_argument("--rig", action="append", metavar="NAME", help="only this rig's items (repeatable)")
        p.set_defaults(func={"list": _cmd_list, "status": _cmd_status, "history": _cmd_history}[name])
    r = qs.add_parser("remove", help="remove a pending item")
    r.add_argument("id", type=int)
    r.set_defaults(func=_cmd_remove)
    m = qs.add_parser("move", help="move a pending item")
    m.add_argument("id", type=int)
    m.add_argument("--to", type=int, required=True, metavar="POSITION", help="1 = next")
    m.set_defaults(func=_cmd_move)
    _add_queue_run_parser(qs)
    for name, helptext in (("pause", "do not start the next item"), ("resume", "start items again"),
                           ("stop", "finish the current item, then the worker exits 0"),
                           ("abort", "stop now: the hand stopped and disabled, the item aborted")):
        p = qs.add_parser(name, help=helptext)
        if name == "abort":
            p.add_argument("item", type=int, nargs="?", metavar="ITEM", help="the running item to abort, on whatever "
                           "PC runs it (default: every running item)")
        else:
            p.add_argument("--rig", action="append", metavar="NAME", help="only this rig's worker (repeatable; "
                           "default: every rig)")
        p.set_defaults(func=_cmd_control(name))
    _add_queue_notify_parser(qs)
    return qs


def _add_queue_add_parser(qs) -> None:
    """`lmee queue add`, adaptive campaigns included."""
    a = qs.add_parser("add", help="queue a campaign; prints its id")
    a.add_argument("campaign", metavar="CAMPAIGN.yaml")
    a.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a campaign key")
    a.add_argument("--name", help="the item's name (default: the campaign's)")
    a.add_argument("--on-failure", choices=("stop", "continue"), default="stop",
                   help="stop (default): the item goes back to the front and the worker stops; continue: the next runs")
    a.add_argument("--retries", type=int, default=0, metavar="N", help="retry a failed item N times first")
    g = a.add_argument_group("adaptive campaigns", "after the campaign the worker identifies the hand, designs the "
                             "next runs (lmee design) and queues the campaign again with them, at the front, until "
                             "every target is met, the budget is spent or the gain is negligible")
    g.add_argument("--adaptive", action="store_true", help="run the campaign as an adaptive one")
    g.add_argument("--target", action="append", default=[], metavar="KEY=HALF_WIDTH",
                   help="a fitted parameter's wanted 95 %% half-width, e.g. hand.L_mm=0.05 (repeatable)")
    g.add_argument("--max-runs", type=int, metavar="N", help="the run budget, the campaign's first runs included")
    g.add_argument("--batch", type=int, metavar="N", help="runs designed per step (default 1)")
    g.add_argument("--candidates", metavar="grasp_angle_deg=LOW:HIGH:STEP", help="candidate runs (default "
                   "grasp_angle_deg=1.2:9.6:0.3)")
    g.add_argument("--criterion", choices=("D", "A"), help="D (default) or A")
    g.add_argument("--min-gain", type=float, metavar="FRACTION", help="stop when the best proposal shrinks no unmet "
                   "target by this fraction (default 0.05)")
    a.set_defaults(func=_cmd_add)


def _add_queue_run_parser(qs) -> None:
    """`lmee queue run`: the worker."""
    w = qs.add_parser("run", help="the worker (foreground)")
    w.add_argument("--until-empty", action="store_true", help="exit 0 when the queue is empty")
    w.add_argument("--lab-config", metavar="FILE", help="lab settings (default config/lab.yaml): notify")
    w.add_argument("--live", metavar="[HOST:]PORT", help="each run serves the live view for Foxglove there "
                   "(host default 127.0.0.1)")
    w.add_argument("--no-rig-check", action="store_true", help="skip `lmee rig check` before each item that "
                   "acquires (default: an item whose rig fails the check fails with the check's lines)")
    w.add_argument("--workdir", metavar="DIR", help="Snakemake's working directory: its .snakemake/ metadata and "
                   "locks, and relative `results` paths (default: the workflow's folder)")
    w.add_argument("--rig", action="append", metavar="NAME", help="serve only this rig's items (repeatable; "
                   "default: the rigs the queue names whose rig config file is on this PC); one worker per rig")
    w.set_defaults(func=_local_only(_cmd_run))


def _add_queue_notify_parser(qs) -> None:
    """`lmee queue notify`."""
    n = qs.add_parser("notify", help="where to send a message when an item ends")
    n.add_argument("--email-to", metavar="A,B", help="recipients")
    n.add_argument("--email-from", metavar="ADDR")
    n.add_argument("--smtp-host", metavar="HOST")
    n.add_argument("--smtp-port", type=int, metavar="PORT")
    n.add_argument("--starttls", action="store_true", help="STARTTLS before sending")
    n.add_argument("--smtp-user", metavar="USER")
    n.add_argument("--smtp-password-env", metavar="VAR", help="the environment variable with the password")
    n.add_argument("--webhook", metavar="URL", help="JSON POST to this URL")
    n.add_argument("--command", dest="notify_command", metavar="CMD",
                   help="run this command, the facts in LMEE_* variables")
    n.add_argument("--suspended-after-s", type=float, metavar="S", help="also notify a suspension longer than this")
    n.add_argument("--clear", action="store_true", help="no notifications")
    n.add_argument("--test", action="store_true", help="send a test message now")
    n.set_defaults(func=_local_only(_cmd_notify))


def _add_schedule_parser(sub):
    """`lmee schedule ACTION`; returns its actions."""
    sp = sub.add_parser("schedule", help="add campaigns to the queue at set times (cron)")
    sp.add_argument("--queue", metavar="PATH", help="queue database (default $LMEE_QUEUE, else results/queue.sqlite)")
    ss = sp.add_subparsers(dest="schedule_command", required=True, metavar="ACTION")
    a = ss.add_parser("add", help="a schedule; prints its id")
    a.add_argument("--cron", required=True, metavar="EXPR", help="minute hour day month weekday, e.g. '0 2 * * *'")
    a.add_argument("campaign", metavar="CAMPAIGN.yaml")
    a.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a.add_argument("--name", default="scheduled-{date:%Y%m%d-%H%M}", help="each occurrence's campaign name "
                   "(default scheduled-{date:%%Y%%m%%d-%%H%%M})")
    a.add_argument("--timezone", default="UTC", metavar="TZ", help="e.g. Europe/Berlin (default UTC)")
    a.add_argument("--catchup", choices=("one", "none"), default="one",
                   help="missed occurrences while no worker ran: one item (default) or none")
    a.set_defaults(func=_cmd_schedule_add)
    p = ss.add_parser("list", help="each schedule and its next occurrence")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_schedule_list)
    for name, field, value in (("remove", "delete", True), ("enable", "enabled", 1), ("disable", "enabled", 0)):
        p = ss.add_parser(name)
        p.add_argument("id", type=int)
        p.set_defaults(func=_cmd_schedule_set(field, value))
    return ss


# -- the lab service and its tokens
def _cmd_tokens(args) -> int:
    from lmee.lab.tokens import check_name

    with _queue(args) as q:
        if args.tokens_command == "add":
            token = q.add_token(args.name, args.scope, args.rig, args.expires)
            print(token)
            log.info("token %s (scope %s%s): shown once, kept only as its hash; give it to its holder now "
                     "(a file of its own, mode 600: lmee queue --token-file FILE, or sign in at the dashboard)",
                     args.name, args.scope, f", rigs {', '.join(args.rig)}" if args.rig else "")
        elif args.tokens_command == "revoke":
            q.revoke_token(check_name(args.name))
        else:
            rows = [t.as_dict() for t in q.tokens()]
            _print(rows, args.json, [f"{t['name']:<20} {t['scope']:<8} rigs {', '.join(t['rigs']) if t['rigs'] else 'every'}"
                                     f"  created {_iso(t['created'])}  last used {_iso(t['last_used']) or 'never'}  "
                                     f"expires {_iso(t['expires']) or 'never'}"
                                     + (f"  REVOKED {_iso(t['revoked'])}" if t["revoked"] else "")
                                     for t in rows] or ["(no tokens)"])
    return 0


def _add_tokens_parser(sub):
    from lmee.lab.tokens import SCOPES

    tp = sub.add_parser("tokens", help="the lab service's tokens (lmee serve)",
                        description="Tokens for lmee serve, kept in the queue's database as their SHA-256 only. "
                                    "Scopes, each including the ones before it: read (every GET), queue (add, "
                                    "remove, move), operate (abort, pause, resume, stop), admin (tokens).")
    tp.add_argument("--queue", metavar="PATH", help="queue database (default $LMEE_QUEUE, else results/queue.sqlite)")
    ts = tp.add_subparsers(dest="tokens_command", required=True, metavar="ACTION")
    a = ts.add_parser("add", help="a new token; prints it, once")
    a.add_argument("name", metavar="NAME", help="who holds it (shown in the history of what it changed)")
    a.add_argument("--scope", required=True, choices=SCOPES)
    a.add_argument("--rig", action="append", metavar="NAME", help="only these rigs' items and controls "
                   "(repeatable; default every rig)")
    a.add_argument("--expires", type=float, metavar="DAYS", help="valid for this many days (default: until revoked)")
    ls = ts.add_parser("list", help="names, scopes, rigs, created, last used, expires (never the tokens)")
    ls.add_argument("--json", action="store_true")
    r = ts.add_parser("revoke", help="a token no longer valid, at once")
    r.add_argument("name", metavar="NAME")
    for p in (a, ls, r):
        p.set_defaults(func=_cmd_tokens)
    return ts


def _cmd_serve(args) -> int:
    from lmee.catalog import catalog_url
    from lmee.lab.server import ServeSettings, check_bind, create_app, listening_socket, uvicorn_server

    tls = bool(args.tls_cert or args.tls_key)
    if tls and not (args.tls_cert and args.tls_key):
        raise InputError("--tls-cert and --tls-key go together")
    for f in (args.tls_cert, args.tls_key) if tls else ():
        if not Path(f).is_file():
            raise InputError(f"{f}: no such file (--tls-cert/--tls-key)")
    check_bind(args.host, tls, args.behind_proxy)
    roots = [Path(r) for r in (args.results or ["results"])]
    for r in roots:
        if not r.is_dir():
            raise InputError(f"--results {r}: not a directory")
    app = create_app(ServeSettings(queue=args.queue, catalog=catalog_url(args.catalog), results=roots, tls=tls,
                                   behind_proxy=args.behind_proxy, repo=_repo()))
    sock = listening_socket(args.host, args.port)
    host, port = sock.getsockname()[:2]
    url = f"{'https' if tls else 'http'}://{'[' + host + ']' if ':' in host else host}:{port}/"
    print(f"lmee serve: {url} (queue {app.state.queue.url}, results {', '.join(str(r) for r in roots)})", flush=True)
    server = uvicorn_server(app, args.tls_cert, args.tls_key)
    server.run(sockets=[sock])
    return 0


def _add_serve_parser(sub) -> None:
    s = sub.add_parser("serve", help="the lab from a browser: an HTTP API and a dashboard over the queue",
                       description="An HTTP API (/api/v1, its OpenAPI document at /api/v1/openapi.json) and a "
                                   "dashboard over the lab queue, the run catalogue and the results. It never drives "
                                   "a hand: what it changes is a row in the queue, which the workers act on. Every "
                                   "route but /healthz and /login needs a token (lmee tokens add).")
    s.add_argument("--host", default="127.0.0.1", help="the address to listen on (default 127.0.0.1; another needs "
                   "TLS, or --behind-proxy)")
    s.add_argument("--port", type=int, default=8780, help="default 8780; 0: any free port (printed)")
    s.add_argument("--queue", metavar="PATH", help="queue database (default $LMEE_QUEUE, else results/queue.sqlite)")
    s.add_argument("--catalog", metavar="URL", help="the run catalogue (default $LMEE_CATALOG, else "
                   "results/catalog.sqlite)")
    s.add_argument("--results", action="append", metavar="DIR", help="a folder whose files /api/v1/files serves "
                   "(reports, summaries, figures, runs; repeatable; default results)")
    s.add_argument("--tls-cert", metavar="FILE", help="serve HTTPS with this certificate (PEM)")
    s.add_argument("--tls-key", metavar="FILE", help="... and this key (PEM)")
    s.add_argument("--behind-proxy", action="store_true", help="a reverse proxy with TLS is in front: any --host, "
                   "the client's address from X-Forwarded-For, cookies Secure")
    s.set_defaults(func=_cmd_serve)
