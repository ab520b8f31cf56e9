"""The ``lmee`` command line.

Bad input gives one line on stderr naming the file, key or value, and exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from pathlib import Path

from lmee.errors import InputError, QueueUnavailable
from lmee.progress import progress_printer
from lmee.tables import write_table

log = logging.getLogger("lmee")


def _cli_provenance() -> dict:
    from lmee import __version__
    return {"lmee_version": __version__, "command": " ".join(["lmee", *sys.argv[1:]])}


def write_atomically(path: Path, write) -> None:
    """Call ``write(tmp_path)`` and rename the result onto ``path`` only if it succeeded."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise InputError(f"{path}: output directory {path.parent} does not exist")
    # Same suffix as the target, so writers that infer the format from it still can.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".part{path.suffix}", dir=path.parent or ".")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _cmd_simulate(args: argparse.Namespace) -> int:
    from lmee.model.params import load_params, parse_overrides
    from lmee.model.simulation import simulate

    params = load_params(args.config, parse_overrides(args.set))
    progress = progress_printer(f"simulate {args.grasp_angle:g} deg") if args.solver == "nelder-mead" else None
    table = simulate(args.grasp_angle, params=params, step_deg=args.step, solver=args.solver, progress=progress)
    write_table(table, Path(args.output), provenance=_cli_provenance(), title="LMEE simulation of the protocol",
                float_format="%.12g",
                simulation={"grasp_angle_deg": args.grasp_angle, "protocol_step_deg": args.step,
                            "solver": args.solver, "parameters": params.as_dict()})
    lost = int((~table["contact"]).sum())
    log.info("wrote %s: %d basic motions, %d without contact", args.output, len(table), lost)
    return 0


def _cmd_appendix(args: argparse.Namespace) -> int:
    from lmee.model.appendix import appendix_grid
    from lmee.model.params import load_params, parse_overrides
    from lmee.plots import plot_appendix

    table = appendix_grid(load_params(args.config, parse_overrides(args.set)))
    out = Path(args.output)
    if out.suffix.lower() == ".csv":
        raise InputError(f"{out}: give the figure's name (e.g. appendix.png); the table goes beside it as .csv")
    write_table(table, out.with_suffix(".csv"), provenance=_cli_provenance(), title="the Appendix check",
                float_format="%.10g")
    write_atomically(out, lambda p: plot_appendix(table, p))
    upright = table[table["theta_p_deg"] == 0]
    first, last = upright.iloc[0], upright.iloc[-1]
    log.info("wrote %s and %s: springs / eq. (2) = %.4f at d = %.2f mm, %.4f at d = %.2f mm",
             out, out.with_suffix(".csv"), first["ratio_springs_to_eq2"], first["d_mm"],
             last["ratio_springs_to_eq2"], last["d_mm"])
    return 0


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: a SLURM job's or a container's
    share, not the host's count)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):          # not Linux
        return os.cpu_count() or 1


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (a bad one is argparse's one-line usage error)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be at least 1")
    return n


def _cmd_extract(args: argparse.Namespace) -> int:
    from lmee.vision.extract import extract_poses, load_extract_settings, settle_process
    from lmee.model.params import parse_overrides

    settle_process()
    settings = load_extract_settings(args.config, parse_overrides(args.set))
    out = Path(args.output)
    if out.parent and not out.parent.exists():
        raise InputError(f"{out}: output directory {out.parent} does not exist")
    progress = progress_printer(f"extract {Path(args.run).name}")
    res = extract_poses(args.run, settings, progress=progress, workers=args.workers)
    if progress is not None and sys.stderr.isatty():
        sys.stderr.write("\n")
    from lmee.vision.extract import write_poses

    prov = {**_cli_provenance(), "rig": res.run.get("rig_kind", "?"), "simulated": bool(res.run.get("simulated")),
            "source_run": str(Path(args.run).resolve())}
    write_poses(res.table, out, prov, res.run, res.suspensions)
    bad = ", ".join(f"{n} {r}" for r, n in sorted(res.bad_reasons.items())) or "none"
    cal = res.calibration
    how = "none" if cal is None else f"{cal.method} ({cal.mm_per_px:.4f} mm/px, rotation {cal.rotation_deg:.2f} deg)"
    log.info("wrote %s: %d frames, %d usable; bad: %s; calibration: %s", out, res.frames, res.ok_frames, bad, how)
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from lmee.runfile import RunFileError, recover_run

    try:
        rep = recover_run(args.broken, args.output)
    except RunFileError as exc:
        print(f"lmee recover: error: {exc}", file=sys.stderr)
        return 1
    expected = f" of {rep.expected_messages}" if rep.expected_messages is not None else ""
    state = "finished" if rep.complete else f"unfinished ({rep.problem or 'no footer'})"
    print(f"{args.output}: kept {rep.kept_messages}{expected} messages and {rep.kept_metadata} metadata "
          f"records; input was {state}; {rep.lost_bytes} bytes after the last complete record discarded")
    return 3 if rep.lost_something else 0


def _cmd_archive(args: argparse.Namespace) -> int:
    from lmee.files import FileBusy
    from lmee.runfile import RunFileError
    from lmee.runfile.archive import archive_run

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {out}: not a directory (an archive keeps each run's file name)")
    runs = [Path(r) for r in args.runs]
    names: dict[str, Path] = {}
    for r in runs:
        if r.name in names and names[r.name].resolve() != r.resolve():
            raise InputError(f"{r}: the same file name as {names[r.name]}; archive them to different folders")
        names[r.name] = r
        if not r.is_file():
            raise InputError(f"{r}: no such run file")
    out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for r in names.values():
        dst = out / r.name
        if dst.exists():
            print(f"{dst}: exists; skipped (an archive never overwrites a file)")
            continue
        progress = progress_printer(f"archive {r.name}")
        try:
            rep = archive_run(r, dst, threads=args.threads, progress=progress)
        except (RunFileError, FileBusy) as exc:          # this run stays as it is; the others go on
            print(f"lmee archive: error: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(f"{dst}: {rep.frames} frames as lossless WebP, {rep.source_bytes / 1e6:.1f} -> "
              f"{rep.archive_bytes / 1e6:.1f} MB ({-100 * rep.saved:+.1f} %), every message read back; "
              f"{rep.seconds:.1f} s")
    return 1 if failed else 0


def _parse_bounds(items, keys) -> dict:
    """``--bounds KEY=LO:HI`` → {key: (lo, hi)}; the key must be one being fitted."""
    out = {}
    for item in items:
        key, sep, rng = item.partition("=")
        lo, sep2, hi = rng.partition(":")
        try:
            if not (sep and sep2):
                raise ValueError
            lo_v, hi_v = float(lo), float(hi)
        except ValueError:
            raise InputError(f"--bounds {item!r}: expected KEY=LO:HI, e.g. hand.d_fi_mm=2:30") from None
        if key not in keys:
            raise InputError(f"--bounds {item!r}: {key} is not one of the fitted parameters ({', '.join(keys)})")
        if not lo_v < hi_v:
            raise InputError(f"--bounds {item!r}: LO must be below HI")
        out[key] = (lo_v, hi_v)
    return out


def _cmd_identify(args: argparse.Namespace) -> int:
    import json

    from lmee.analysis.identify import identify, load_runs
    from lmee.model.params import load_params

    base = load_params(args.config)
    keys = [k.strip() for k in args.params.split(",") if k.strip()]
    for k in keys:
        base.get(k)                      # raises for an unknown key
    try:
        s_xy, s_th = (float(v) for v in args.noise.split(","))
        if not (s_xy > 0 and s_th > 0):
            raise ValueError
    except ValueError:
        raise InputError(f"--noise {args.noise!r}: expected MM,DEG, two positive numbers (e.g. 0.05,0.05)") from None
    runs, excluded = load_runs(((str(f), f) for f in args.poses), step_deg=args.step)
    for why in excluded.values():
        log.warning("%s", why)
    fit = identify(runs, keys, base, s_xy_mm=s_xy, s_theta_deg=s_th, bootstrap=args.bootstrap, excluded=excluded,
                   determined_within=args.determined_within, bounds=_parse_bounds(args.bounds, keys),
                   profile=not args.no_profile)
    doc = {"fit": fit.as_dict(), "parameters_file": args.config or "config/hand.yaml"}
    (log.info if fit.goodness["fits"] else log.warning)("%s", fit.goodness["line"])
    write_atomically(Path(args.output), lambda p: p.write_text(json.dumps(doc, indent=1)))
    for k in keys:
        lo, hi = fit.ci[k]
        log.info("%s = %.4f (start %.4f), 95%% interval %.4f .. %.4f%s", k, fit.estimate[k], fit.start[k], lo, hi,
                 " — NOT DETERMINED" if k in fit.not_determined else "")
    for flag in fit.not_separable:
        if flag != fit.goodness["line"]:            # (said above, once)
            log.warning("%s", flag)
    log.info("wrote %s: %d runs fitted, %d excluded, %.1f s", args.output, len(runs), len(excluded), fit.seconds)
    return 0


def _cmd_review(args: argparse.Namespace) -> int:
    from lmee.view import review_run

    out = Path(args.output) if args.output else Path(args.run).with_suffix(".review.mcap")
    from lmee.model.params import parse_overrides
    from lmee.vision.extract import load_extract_settings, settle_process
    settle_process()
    settings = load_extract_settings(args.config, parse_overrides(args.set))   # as `lmee extract` measures
    res = review_run(args.run, out, every=args.every, progress=progress_printer(f"review {Path(args.run).name}"),
                     settings=settings)
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    log.info("wrote %s: %d frames (%d images, %d poses) in %.1f s (%.0f frames/s)", out, res["frames"], res["images"],
             res["poses"], res["seconds"], res["frames"] / max(res["seconds"], 1e-9))
    if res["undecodable"]:
        log.warning("%s: %d recorded frame(s) could not be decoded and are not in the review (first: %s)",
                    args.run, res["undecodable"], res["first_undecodable"])
    return 0


def _cmd_runs(args: argparse.Namespace) -> int:
    import csv
    import json

    from lmee.catalog import COLUMNS, Catalog, jsonable, parse_filter, run_files

    if args.runs_command == "index":
        files = run_files(args.paths)
        cat = Catalog(args.catalog)
        got = cat.index(files, progress=progress_printer("index"), verify=args.verify)
        if sys.stderr.isatty():
            sys.stderr.write("\n")
        # files just indexed exist: only the folders named can hold rows whose files vanished
        missing = cat.mark_missing([Path(p) for p in args.paths if Path(p).is_dir()])
        log.info("%s: %d files: %d added, %d updated, %d unchanged, %d unreadable or damaged; %d now missing",
                 cat.url, len(files), got["added"], got["updated"], got["unchanged"], got["unreadable"],
                 missing + got["missing"])
        for path, state, reason in got["problems"]:
            print(f"lmee runs index: {path}: {state}: {reason}", file=sys.stderr)
        return 1 if got["problems"] else 0
    # the command line's own errors first (a filter the shell cut), then the catalogue's
    filters = [parse_filter(f) for f in args.filters] if args.runs_command == "list" else []
    cat = Catalog(args.catalog, create=False)
    if args.runs_command == "show":
        rows = cat.show(args.run)
        if not rows:
            raise InputError(f"{args.run}: no run with this id or path in {cat.url}")
        print(json.dumps([jsonable(r) for r in rows], indent=1))
        return 0
    columns = args.columns.split(",") if args.columns else None
    for c in columns or ():
        if c not in COLUMNS:
            raise InputError(f"--columns {c!r}: unknown; known: {', '.join(COLUMNS)}")
    rows = cat.query(filters, args.since, args.until, columns)
    if args.json:
        print(json.dumps([jsonable(r) for r in rows], indent=1))
    else:
        cols = columns or (["run_id", "state", "campaign", "rig", "grasp_angle_deg", "start_utc", "frames",
                            "suspensions", "faults", "path"] if not args.csv else list(COLUMNS))
        w = csv.writer(sys.stdout)
        w.writerow(cols)
        for r in rows:
            w.writerow([json.dumps(r[c]) if isinstance(r[c], (dict, list)) else r[c] for c in cols])
    if not rows:
        log.info("no run in %s matches", cat.url)
    return 0


def _design_protocol(args, base: dict, doc: dict) -> tuple[float, int, str]:
    """The basic motion and frame spacing of the runs to design, and where they come from:
    the command line, the campaign (--campaign), the fit's runs (fit.json's ``runs``), or —
    said as an assumption — the paper's 0.1 deg and a frame every 2."""
    runs = list((doc.get("fit", {}).get("runs") or {}).values())

    def common(key):
        values = {r.get(key) for r in runs if r.get(key) is not None}
        return values.pop() if len(values) == 1 else None

    def pick(given, key, default):
        if given:
            return given, "given"
        if key in base:
            return base[key], f"campaign {args.campaign}"
        if common(key) is not None:
            return common(key), f"the fit's {len(runs)} runs"
        return default, "ASSUMED: the fit does not record its runs'; give --step/--frame-every"

    step, s_from = pick(args.step, "protocol_step_deg", 0.1)
    every, e_from = pick(args.frame_every, "frame_every_steps", 2)
    said = s_from if s_from == e_from else f"step: {s_from}; frames: {e_from}"
    return float(step), int(every), said


def _cmd_design(args: argparse.Namespace) -> int:
    import json

    import yaml

    from lmee.analysis.design import as_added_run, design_runs, parse_candidates
    from lmee.config import load_yaml
    from lmee.model.params import load_params

    try:
        doc = json.loads(Path(args.fit).read_text())
        doc["fit"]["keys"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{args.fit}: not a fit document of lmee identify ({exc})") from None
    try:
        angles = parse_candidates(args.candidates)
        limits = None
        if args.joint_limits:
            lo, hi = (float(v) for v in args.joint_limits.split(":"))
            limits = (lo, hi)
    except ValueError as exc:
        if args.joint_limits and "candidates" not in str(exc):
            raise InputError(f"--joint-limits {args.joint_limits!r}: expected LOW:HIGH in deg, e.g. -25:35") from None
        raise InputError(str(exc)) from None
    base = load_yaml(args.campaign, "campaign") if args.campaign else {}
    # the runs are of the kind of the fit's runs (fit.json records each one's step and frame
    # spacing), else the campaign's, unless given; what was assumed is said
    step_deg, frame_every, said = _design_protocol(args, base, doc)
    (log.warning if "ASSUMED" in said else log.info)("designing runs at %g deg basic motions, a frame every %d (%s)",
                                                     step_deg, frame_every, said)
    try:
        design = design_runs(doc, load_params(args.params or base.get("params")), angles, n=args.runs,
                             kind=args.criterion, step_deg=step_deg, frame_every=frame_every,
                             joint_limits_deg=limits)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if args.json:
        print(json.dumps(design.as_dict(), indent=1))
    else:
        for line in design.lines():
            print(line)
    if args.output:
        proposed = [as_added_run(p) for p in design.proposed]
        if args.campaign:      # the same campaign with the runs added: identify then refits on them all
            nxt = {**base, "added_runs": list(base.get("added_runs") or []) + proposed}
        else:
            nxt = {"campaign": "design-next", "grasp_angles_deg": [], "added_runs": proposed, "repetitions": 1,
                   "protocol_step_deg": step_deg, "frame_every_steps": frame_every}
        out = Path(args.output)
        if out.exists():
            raise InputError(f"{out}: exists; a design is never written over")
        out.write_text(f"# lmee design {args.fit}: {design.criterion}-optimal next runs ({design.search} search)\n"
                       + yaml.safe_dump(nxt, sort_keys=False))
        log.info("wrote %s: the campaign of the %d proposed runs (lmee queue add %s)", out, len(design.proposed), out)
    return 0


def _add_runs_parser(sub) -> None:
    rp = sub.add_parser("runs", help="the run catalogue: index run files, find them by what they are",
                        description="A catalogue of run files (one row each, from their summaries and metadata): "
                                    "index them, then list and show them by what they are.")
    rp.add_argument("--catalog", metavar="URL", help="catalogue URL or SQLite file (default $LMEE_CATALOG, else "
                                                     "results/catalog.sqlite)")
    rs = rp.add_subparsers(dest="runs_command", required=True, metavar="ACTION")
    ix = rs.add_parser("index", help="add run files (files, folders recursively, globs)",
                       description="Add run files to the catalogue (a row each; unchanged files skipped). Every "
                                   "file read has its chunks' CRCs checked (about 3 s per GB): a damaged one is "
                                   "'corrupt', not 'complete'. Exit 1 when any file could not be read or is "
                                   "damaged; each is named.")
    ix.add_argument("paths", nargs="+", metavar="PATH")
    vx = ix.add_mutually_exclusive_group()
    vx.add_argument("--verify", dest="verify", action="store_const", const="all", default="new",
                    help="check the CRCs of unchanged files too (a disk that rots)")
    vx.add_argument("--no-verify", dest="verify", action="store_const", const="none",
                    help="read summaries and metadata only")
    ls = rs.add_parser("list", help="the runs matching every filter (KEY OP VALUE, OP one of = != > >= < <= ~)")
    ls.add_argument("filters", nargs="*", metavar="FILTER", help="e.g. rig=lab 'grasp_angle_deg>=4.8' state=complete "
                                                                 "suspensions=0 'campaign~nightly-*' 'hand.L_mm<82' "
                                                                 "(quote > < * : the shell's otherwise)")
    ls.add_argument("--since", metavar="T", help="started at or after (a date or ISO date-time, UTC)")
    ls.add_argument("--until", metavar="T", help="started before")
    fmt = ls.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="every field, as JSON")
    fmt.add_argument("--csv", action="store_true", help="every field, as CSV")
    ls.add_argument("--columns", metavar="A,B,...", help="the columns to print")
    sh = rs.add_parser("show", help="one run's row (by run id or path)")
    sh.add_argument("run", metavar="RUN")
    group_option_after_actions(rs, "--catalog", metavar="URL", help="as before the action")
    rp.set_defaults(func=_cmd_runs)


def group_option_after_actions(actions, *flags, **kw) -> None:
    """A command group's option (``lmee runs --catalog URL index``) accepted after its action
    too (``lmee runs index DIR --catalog URL``), where people type it; given in both places,
    the one after the action wins."""
    for parser in actions.choices.values():
        parser.add_argument(*flags, default=argparse.SUPPRESS, **kw)


def _parameter_arguments(p) -> None:
    """``--config FILE`` and ``--set KEY=VALUE``: the hand's parameters, as every command that
    simulates takes them."""
    p.add_argument("--config", metavar="FILE", help="parameter file (default config/hand.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a parameter, e.g. --set hand.L_mm=85 (repeatable)")


def _add_simulate_parser(sub) -> None:
    """`lmee simulate`."""
    sim = sub.add_parser("simulate", help="simulate the paper's protocol with the LMEE model",
                         description="Simulate the 7-operation protocol of the paper (§V) for one "
                                     "grasp angle; one CSV row per basic motion.")
    sim.add_argument("--grasp-angle", type=float, required=True, metavar="DEG",
                     help="joint angle of Operation 1 in degrees (the paper: 2.4 3.6 4.8 6.0 7.2)")
    sim.add_argument("--step", type=float, default=0.1, metavar="DEG",
                     help="joint increment of one basic motion in degrees (default 0.1)")
    sim.add_argument("--solver", choices=("exact", "nelder-mead"), default="exact",
                     help="exact: reduced form, fast (default); nelder-mead: the paper's search")
    _parameter_arguments(sim)
    sim.add_argument("-o", "--output", required=True, metavar="FILE.csv", help="output table")
    sim.set_defaults(func=_cmd_simulate)


def _add_appendix_parser(sub) -> None:
    """`lmee appendix`."""
    app = sub.add_parser("appendix", help="the Appendix check: eq. (2) against the virtual-spring integral",
                         description="Integrate the virtual-spring energy (13)-(14) over the hemisphere for a "
                                     "range of d and theta_p, compare it with eq. (2) and Fig. 11's claim; "
                                     "writes the figure and a CSV table beside it.")
    _parameter_arguments(app)
    app.add_argument("-o", "--output", required=True, metavar="FIG.png", help="figure (PNG or PDF)")
    app.set_defaults(func=_cmd_appendix)


def _add_extract_parser(sub) -> None:
    """`lmee extract`."""
    ext = sub.add_parser("extract", help="object poses from a run file's camera frames",
                         description="One CSV row per camera frame of RUN.mcap: time, protocol operation, "
                                     "joint angles, the marker's centre (mm, relative to the first frame) and "
                                     "orientation (deg) in the hand's frame, and whether the frame was usable.")
    ext.add_argument("run", metavar="RUN.mcap", help="run file (finished or unfinished)")
    ext.add_argument("--config", metavar="FILE", help="YAML with vision/marker/calibration sections")
    ext.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a setting, e.g. --set vision.threshold=120 (repeatable)")
    ext.add_argument("--workers", type=_positive_int, default=min(usable_cores(), 4), metavar="N",
                     help="processes measuring a finished run's frames (default: the cores this process may use, "
                          "at most 4; the table is the same with 1)")
    ext.add_argument("-o", "--output", required=True, metavar="POSES.csv", help="output table")
    ext.set_defaults(func=_cmd_extract)


def _add_recover_parser(sub) -> None:
    """`lmee recover`."""
    rec = sub.add_parser("recover", help="rewrite the complete part of a broken run file",
                         description="Copy every complete message and metadata record of a truncated or "
                                     "unfinished run into a new valid file. Exit 0: nothing lost; 3: some "
                                     "data lost; 1: nothing could be read.")
    rec.add_argument("broken", metavar="BROKEN.mcap")
    rec.add_argument("-o", "--output", required=True, metavar="FIXED.mcap", help="new file (never overwritten)")
    rec.set_defaults(func=_cmd_recover)


def _add_archive_parser(sub) -> None:
    """`lmee archive`."""
    arc = sub.add_parser("archive", help="smaller copies of finished runs, for keeping (lossless WebP frames)",
                         description="Write each finished run again into DIR under its own name (format v4): "
                                     "its camera frames as lossless WebP (foxglove.CompressedImage), every other "
                                     "record as it was. ~15 % smaller than a recording (format v3), ~29 % than "
                                     "format v2; extraction reads it ~2.5x slower. Each frame is checked to decode "
                                     "to the same pixels and the written file to read back the same messages; "
                                     "the runs themselves are only read, and a file in DIR is never overwritten. "
                                     "Exit 1 when a run could not be archived.")
    arc.add_argument("runs", nargs="+", metavar="RUN.mcap", help="finished run files (format v2 or v3)")
    arc.add_argument("-o", "--output", required=True, metavar="DIR", help="the archive's folder (made if missing)")
    arc.add_argument("--threads", type=_positive_int, default=min(usable_cores(), 4), metavar="N",
                     help="frames encoded side by side (default: the cores this process may use, at most 4)")
    arc.set_defaults(func=_cmd_archive)


def _add_identify_parser(sub) -> None:
    """`lmee identify`."""
    idf = sub.add_parser("identify", help="fit the hand's geometry to recorded runs",
                         description="Fit geometry parameters so that the LMEE simulation of each run's protocol "
                                     "matches its extracted path (robust least squares). The reported 95 % interval "
                                     "includes the model error measured between runs (each run is also fitted "
                                     "alone); Jacobian and bootstrap intervals beside it. Flags what the data "
                                     "cannot separate or determine.")
    idf.add_argument("poses", nargs="+", metavar="POSES.csv", help="pose tables from lmee extract")
    idf.add_argument("--params", default="hand.L_mm,hand.d_fi_mm", metavar="KEYS",
                     help="comma-separated keys to fit (default hand.L_mm,hand.d_fi_mm); hand.E_MPa is refused")
    idf.add_argument("--config", metavar="FILE", help="starting parameters (default config/hand.yaml)")
    idf.add_argument("--step", type=float, default=None, metavar="DEG",
                     help="the runs' basic motion (default: from each table's header, written by lmee extract)")
    idf.add_argument("--bootstrap", type=int, default=30, metavar="N", help="bootstrap resamples over runs (0: none)")
    idf.add_argument("--determined-within", type=float, default=0.1, metavar="FRACTION",
                     help="report a parameter not determined when its interval's half-width exceeds this "
                          "fraction of its value (default 0.1)")
    idf.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI",
                     help="search a parameter only in [LO, HI] (default: from ±30 %% of the start, widened while "
                          "the fit stops at an edge, never past what makes a hand)")
    idf.add_argument("--noise", default="0.1,0.2", metavar="MM,DEG",
                     help="the camera's repeatability, x/y in mm and θ in deg (default 0.1,0.2): the residuals' scale "
                          "and the chi2/nu that says whether the fit explains the runs")
    idf.add_argument("--no-profile", action="store_true",
                     help="do not refit the determined parameters with a not-determined one fixed at its "
                          "interval's ends (their intervals then do not carry its uncertainty)")
    idf.add_argument("-o", "--output", required=True, metavar="FIT.json")
    idf.set_defaults(func=_cmd_identify)


def _add_review_parser(sub) -> None:
    """`lmee review`."""
    rev = sub.add_parser("review", help="a Foxglove-ready review file for a recorded run",
                         description="Write REVIEW.mcap for a recorded or archived run: its frames (every n-th), "
                                     "the measured pose, the LMEE prediction, their difference, transforms and "
                                     "image annotations, all in Foxglove's well-known schemas. The run file is "
                                     "only read.")
    rev.add_argument("run", metavar="RUN.mcap")
    rev.add_argument("-o", "--output", metavar="REVIEW.mcap", help="default: RUN.review.mcap beside the run")
    rev.add_argument("--every", type=int, default=1, metavar="N", help="keep every n-th camera frame (default 1)")
    rev.add_argument("--config", metavar="FILE", help="YAML with vision/marker/calibration sections (as for "
                                                      "`lmee extract`: the review's poses are extract's)")
    rev.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a vision.*, marker.* or calibration.* setting (repeatable)")
    rev.set_defaults(func=_cmd_review)


def _add_design_parser(sub) -> None:
    """`lmee design`."""
    dsg = sub.add_parser("design", help="the next runs that most shrink what is unknown about the hand",
                         description="Sequential optimal design on a fit (lmee identify's FIT.json): the candidate "
                                     "runs that maximise log det (D) or minimise the trace of the inverse (A) of the "
                                     "information after them, with the predicted 95 % half-width of every fitted "
                                     "parameter after each; a parameter the model error decides is said so.")
    dsg.add_argument("fit", metavar="FIT.json")
    dsg.add_argument("--candidates", default="grasp_angle_deg=1.2:9.6:0.3",
                     metavar="'grasp_angle_deg=LOW:HIGH:STEP [rotation_deg=LOW:HIGH:STEP]'",
                     help="the candidate runs: grasp angles, and Operation 2's rotations (default the paper's 20 deg)")
    dsg.add_argument("--joint-limits", metavar="LOW:HIGH", help="the joints' range in deg (a rig's hand.limits_deg): "
                     "a candidate whose protocol leaves it is not one")
    dsg.add_argument("--runs", type=_positive_int, default=3, metavar="N", help="runs to propose (default 3)")
    dsg.add_argument("--criterion", choices=("D", "A"), default="D")
    dsg.add_argument("--params", metavar="FILE", help="the hand the fit started from (default: the campaign's, "
                     "else config/hand.yaml)")
    dsg.add_argument("--step", type=float, metavar="DEG", help="the runs' basic motion (default: the campaign's, "
                     "else the fit's runs' as fit.json records them; said either way)")
    dsg.add_argument("--frame-every", type=_positive_int, metavar="N",
                     help="a frame every N basic motions (default: the campaign's, else the fit's runs')")
    dsg.add_argument("--campaign", metavar="CAMPAIGN.yaml", help="the fitted campaign: -o writes it again with the "
                     "proposed runs added (added_runs; its recorded runs are not recorded again)")
    dsg.add_argument("-o", "--output", metavar="NEXT.yaml", help="write the proposed runs as a campaign (without "
                     "--campaign: a new one, design-next, of only these runs)")
    dsg.add_argument("--json", action="store_true", help="the design as one JSON document")
    dsg.set_defaults(func=_cmd_design)


def build_parser() -> argparse.ArgumentParser:
    from lmee import __version__

    parser = argparse.ArgumentParser(prog="lmee", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"lmee {__version__}")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate_parser(sub)
    _add_appendix_parser(sub)
    _add_extract_parser(sub)
    _add_recover_parser(sub)
    _add_archive_parser(sub)
    _add_identify_parser(sub)
    _add_review_parser(sub)
    from lmee.lab.cli import add_parsers
    add_parsers(sub)
    _add_runs_parser(sub)
    _add_design_parser(sub)

    # Commands of other installed packages (the rig's `lmee rig run` lives in `hardware`,
    # which lmee must not import): entry points in the group "lmee.commands".
    from importlib.metadata import entry_points
    for ep in entry_points(group="lmee.commands"):
        try:
            ep.load()(sub)
        except ImportError as exc:  # pragma: no cover - a broken plug-in must not break lmee
            log.debug("lmee command %s unavailable: %s", ep.name, exc)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="lmee: %(message)s", stream=sys.stderr)
    for chatty in ("canopen", "can", "httpx"):  # every SDO transfer, NMT change, HTTP request at INFO: only warnings
        logging.getLogger(chatty).setLevel(logging.WARNING)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"lmee {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:   # a setting a dataclass refused (e.g. --set sim.speed=-1)
        print(f"lmee {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except QueueUnavailable as exc:     # the lab's database away (restarting): one line, try again later
        print(f"lmee {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"lmee {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:      # a file that cannot be read or written: its name and why, no traceback
        print(f"lmee {args.command}: error: {os_error_line(exc)}", file=sys.stderr)
        return 1


def os_error_line(exc: OSError) -> str:
    """One line for an OSError: the file(s) it names and the system's reason."""
    names = [str(n) for n in (exc.filename, exc.filename2) if n is not None]
    reason = exc.strerror or str(exc) or type(exc).__name__
    return f"{' -> '.join(names)}: {reason}" if names else reason


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
