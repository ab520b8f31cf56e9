"""Campaign config: validation against the workflow's schema, defaults, hash, the plan of
runs and each run's rig settings.

Used by ``workflow/rules/common.smk`` once per workflow invocation, so a wrong key, type or
range fails before any job, with a message naming the key.
"""

from __future__ import annotations

import copy
import glob
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from lmee.errors import ConfigError
from lmee.protocol import PAPER_ROTATION_DEG, RunSpec, is_paper_rotation, run_rotation_deg

log = logging.getLogger(__name__)

__all__ = ["validate_campaign", "config_hash", "code_fingerprint", "PlannedRun", "plan_runs", "frozen_selection",
           "run_id_for", "archive_rig_kinds", "campaign_rig_config", "campaign_rig_file",
           "acquire_settings"]


def _with_defaults(validator_class):
    """A jsonschema validator class that also fills in ``default`` values."""
    from jsonschema import validators

    validate_properties = validator_class.VALIDATORS["properties"]

    def set_defaults(validator, properties, instance, schema):
        if isinstance(instance, dict):
            for name, sub in properties.items():
                if "default" in sub and name not in instance:
                    instance[name] = copy.deepcopy(sub["default"])
        yield from validate_properties(validator, properties, instance, schema)

    return validators.extend(validator_class, {"properties": set_defaults})


def _key(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def validate_campaign(config: dict, schema_path: str | os.PathLike, where: str = "config") -> dict:
    """Validate ``config`` against the schema (YAML JSON-Schema), fill defaults; return a copy.

    Raises :class:`ConfigError` naming the first offending key.
    """
    from jsonschema import Draft202012Validator

    from lmee.config import load_yaml
    schema = load_yaml(schema_path, "config schema")
    cfg = copy.deepcopy(dict(config or {}))
    validator = _with_defaults(Draft202012Validator)(schema)
    errors = sorted(validator.iter_errors(cfg), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if errors:
        e = errors[0]
        if e.validator == "additionalProperties":
            extra = sorted(set(e.instance) - set(e.schema.get("properties", {})))
            known = ", ".join(sorted(e.schema.get("properties", {})))
            prefix = _key(e.absolute_path)
            key = ".".join(([prefix] if e.absolute_path else []) + extra[:1])
            hint = (f"; a rig setting goes in rig_set: --set rig_set.{key}.KEY=VALUE" if not e.absolute_path and extra
                    and extra[0] in ("can", "hand", "camera", "sim", "calibration", "marker", "suspenders") else "")
            raise ConfigError(f"{where}: unknown key {key!r} (known here: {known}){hint}")
        raise ConfigError(f"{where}: key {_key(e.absolute_path)}: {e.message}")
    # a second pass fills defaults inside objects created by the first
    for _ in validator.iter_errors(cfg):
        pass
    if cfg.get("analysis") is False and cfg.get("archive") is not None:
        raise ConfigError(f"{where}: key analysis: false records runs only, and an archive reanalysis records "
                          "nothing; leave analysis out (or true) with archive")
    planned = plan_runs(cfg) if cfg.get("archive") is None else None
    if planned == []:
        raise ConfigError(f"{where}: key grasp_angles_deg: the campaign plans no runs (give grasp angles, or "
                          "added_runs)")
    ad = cfg.get("adaptive")
    if ad is not None:
        if cfg.get("archive") is not None or cfg.get("analysis") is False:
            raise ConfigError(f"{where}: key adaptive: an adaptive campaign records and identifies; not with "
                              "archive or analysis: false")
        fitted = cfg["identify"]["params"]
        for k in ad["targets"]:
            if k not in fitted:
                raise ConfigError(f"{where}: key adaptive.targets.{k}: not a fitted parameter (identify.params: "
                                  f"{', '.join(fitted)})")
        if len(planned) > ad["max_runs"]:
            raise ConfigError(f"{where}: key adaptive.max_runs: {ad['max_runs']} runs, fewer than the campaign "
                              f"already plans ({len(planned)})")
    return cfg


def config_hash(config: dict) -> str:
    """12 hex digits of the SHA-256 of the config's canonical JSON, without ``results``:
    where the outputs go is not part of what they are (the same analysis written to two
    folders, e.g. locally and on a cluster, has one hash)."""
    canon = json.dumps({k: v for k, v in config.items() if k != "results"}, sort_keys=True,
                       separators=(",", ":"), default=str)
    return hashlib.sha256(canon.encode()).hexdigest()[:12]


def code_fingerprint(package_dir) -> str:
    """12 hex digits of the SHA-256 over a package's ``*.py`` files (paths and contents):
    what the analysis rules depend on besides their inputs and parameters."""
    from pathlib import Path

    root = Path(package_dir)
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:12]


@dataclass(frozen=True)
class PlannedRun:
    run_id: str
    grasp_angle_deg: float | None     # None: an archive file whose metadata cannot be read
    repetition: int
    archive_path: str | None = None   # reanalysis: the recorded file, never written to
    rotation_deg: float = PAPER_ROTATION_DEG   # Operation 2's rotation (a design may choose another)
    rig_kind: str | None = None       # an archive file's rig (``?``: the file does not say; None: unreadable)

    @property
    def spec(self) -> RunSpec:
        """What is recorded: its grasp angle and Operation 2's rotation."""
        return RunSpec(self.grasp_angle_deg, self.rotation_deg)

    @property
    def paper_protocol(self) -> bool:
        """Whether the run follows the paper's protocol (its rotation): the runs the paper's
        figures and claims compare; every run with a known grasp angle is identified."""
        return is_paper_rotation(self.rotation_deg)


def run_id_for(angle: float, rep: int, rotation_deg: float = PAPER_ROTATION_DEG) -> str:
    """``g<angle>deg_r<n>`` (:meth:`lmee.protocol.RunSpec.run_id`)."""
    return RunSpec(float(angle), float(rotation_deg)).run_id(rep)


def _read_archived(path) -> tuple[float | None, float, str | None]:
    """(grasp angle, Operation 2's rotation: 20 deg where the file does not say) from a run
    file's ``run`` metadata, and the file's rig kind (its ``rig`` metadata, read by then: a
    rig writes it first; ``?`` when the file does not say, None when it cannot be read)."""
    from lmee.runfile import RunFileError, RunReader

    try:
        r = RunReader(path)
        for _ in r.records():
            if "run" in r.metadata:
                break
    except (RunFileError, OSError):       # cannot be read: its own job fails, naming why
        return None, PAPER_ROTATION_DEG, None
    run = r.metadata.get("run", {})
    g = run.get("grasp_angle_deg")
    rig = r.metadata.get("rig")
    kind = str(rig.get("kind") or "?") if isinstance(rig, dict) else "?"
    try:
        return (float(g) if g is not None else None), run_rotation_deg(run), kind
    except (TypeError, ValueError):
        raise RunFileError(f"{path}: its run record's grasp_angle_deg {g!r} or rotation_deg "
                           f"{run.get('rotation_deg')!r} is not a number") from None


def archive_rig_kinds(runs) -> dict[str, int]:
    """How many of an archive campaign's runs (:func:`plan_runs`) each kind of rig recorded, by
    each file's ``rig`` metadata (``sim``, ``lab``; ``?`` where a file does not say): what the
    reanalysis's outputs say about where their data came from. A file that cannot be read is
    not counted: it fails its own job, and no output uses it."""
    kinds: dict[str, int] = {}
    for run in runs:
        if run.rig_kind is not None:
            kinds[run.rig_kind] = kinds.get(run.rig_kind, 0) + 1
    return dict(sorted(kinds.items()))


#: an archive query's frozen selection, in the campaign's results folder
MANIFEST = "manifest.json"


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def frozen_selection(config: dict) -> list[dict]:
    """The runs an archive ``query`` selects from its catalogue, frozen on first use into
    ``<results>/<campaign>/manifest.json`` (path, size, mtime, run id and the sha256 of each
    file, computed once), so the reanalysis can be repeated exactly: later plans read the
    manifest, and a file whose size or mtime changed is hashed again — a different hash is a
    ConfigError naming it, never silently used. A query changed since is refused too (remove
    the manifest, or use a new campaign name, to select again)."""
    from lmee.catalog import Catalog, parse_filter
    from lmee.errors import InputError

    arch = config["archive"]
    manifest = Path(config["results"]) / config["campaign"] / MANIFEST
    query = list(arch["query"])
    if manifest.exists():
        doc = json.loads(manifest.read_text())
        if doc.get("query") != query:
            raise ConfigError(f"{manifest}: froze the selection of query {doc.get('query')}, not {query}; remove "
                              "it (or name a new campaign) to select again")
        for e in doc["runs"]:
            p = Path(e["path"])
            if not p.is_file():
                raise ConfigError(f"{manifest}: {p} is gone since the selection was frozen")
            st = p.stat()
            if (st.st_size, st.st_mtime_ns) != (e["size"], e["mtime_ns"]) and _sha256(p) != e["sha256"]:
                raise ConfigError(f"{manifest}: {p} changed since the selection was frozen (sha256 no longer "
                                  f"{e['sha256'][:12]}…); it is not used in its place")
        return doc["runs"]
    try:
        cat = Catalog(arch.get("catalog"), create=False)
        rows = cat.query([parse_filter(f) for f in query])
    except ConfigError:
        raise
    except InputError as exc:                    # a wrong filter or no catalogue: one line naming it
        raise ConfigError(f"config: archive.query: {exc}") from None
    if not rows:
        raise ConfigError(f"config: archive.query {query} matched no runs in {cat.url}")
    from lmee.catalog import verified_state

    runs = []
    for r in rows:
        p = Path(r["path"])
        if not p.is_file():
            raise ConfigError(f"config: archive.query selects {p} ({r['state']}), which is not there")
        st = p.stat()
        sha = _sha256(p)
        bad = verified_state(p)           # its chunks' CRCs too (a second read, from the page cache)
        if bad is not None:
            cat.set_state(p, *bad)        # the catalogue learns it; the selection leaves it out
            log.warning("archive.query: %s is %s (%s): marked so in %s and left out of the selection", p, bad[0],
                        bad[1], cat.url)
            continue
        runs.append({"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns, "run_id": r["run_id"],
                     "sha256": sha})
    if not runs:
        raise ConfigError(f"config: archive.query {query}: every run it matched in {cat.url} is damaged")
    manifest.parent.mkdir(parents=True, exist_ok=True)
    tmp = manifest.with_name(f".{MANIFEST}.writing")
    tmp.write_text(json.dumps({"query": query, "catalog": cat.url, "runs": runs}, indent=1))
    os.replace(tmp, manifest)
    return runs


def plan_runs(config: dict) -> list[PlannedRun]:
    """The runs of a campaign: grasp angles × repetitions then ``added_runs``, or the archive's files (``runs``
    patterns and a catalogue ``query``'s frozen selection, :func:`frozen_selection`)."""
    arch = config.get("archive")
    if arch:
        paths: list[str] = []
        for pattern in arch.get("runs") or ():
            hits = sorted(glob.glob(pattern))
            if not hits and not any(ch in pattern for ch in "*?["):
                hits = [pattern]          # a named file that is missing fails its own job
            paths.extend(hits)
        if arch.get("runs") and not paths:
            raise ConfigError(f"config: archive.runs matched no files: {arch['runs']}")
        if arch.get("query"):
            paths.extend(e["path"] for e in frozen_selection(config) if e["path"] not in paths)
        out, seen = [], set()
        for p in paths:
            stem = Path(p).name
            stem = stem[: -len(".mcap")] if stem.endswith(".mcap") else stem
            rid, n = stem, 1
            while rid in seen:
                n += 1
                rid = f"{stem}_{n}"
            seen.add(rid)
            g, rot, kind = _read_archived(p)
            out.append(PlannedRun(rid, g, 1, os.path.abspath(p), rot, kind))
        return out
    out = [PlannedRun(run_id_for(float(g), r), float(g), r)
           for g in config["grasp_angles_deg"] for r in range(1, int(config["repetitions"]) + 1)]
    ids = {r.run_id for r in out}
    for entry in config.get("added_runs") or ():          # designed runs: the next free repetition
        spec = RunSpec.parse(entry)
        rep = 1
        while spec.run_id(rep) in ids:
            rep += 1
        out.append(PlannedRun(spec.run_id(rep), spec.grasp_angle_deg, rep, None, spec.rotation_deg))
        ids.add(out[-1].run_id)
    return out


def campaign_rig_config(config: dict, repo=None) -> dict:
    """The rig config mapping a campaign's acquisitions load: its ``rig_config`` file, else
    ``config/rigs/<rig>.yaml`` of ``repo`` (default: this checkout), with the campaign's
    ``rig_set`` overrides."""
    from lmee.config import apply_overrides, load_yaml

    return apply_overrides(load_yaml(campaign_rig_file(config, repo), "the campaign's rig config"),
                           config.get("rig_set") or {})


def campaign_rig_file(config: dict, repo=None) -> Path:
    """A campaign's rig config file: its ``rig_config``, else ``config/rigs/<rig>.yaml`` of
    ``repo`` (default: this checkout)."""
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parents[1]
    return Path(config.get("rig_config") or repo / "config" / "rigs" / f"{config.get('rig', 'sim')}.yaml")


def campaign_is_simulated(config: dict, repo=None) -> bool:
    """Whether a campaign's rig is a simulated one: its rig config's ``kind:`` (the one
    definition; never the rig's name)."""
    return campaign_rig_config(config, repo).get("kind") == "sim"


def acquire_settings(config: dict, run: PlannedRun, repo=None) -> dict:
    """Rig overrides of one run: the campaign's, its frame rate, and (simulated rig) a seed of
    its own, so repetitions and grasp angles do not share noise and bad frames."""
    out = {**config["rig_set"], "camera.frame_every_steps": config["frame_every_steps"]}
    if campaign_is_simulated(config, repo):
        base = int(config["rig_set"].get("sim.seed", 0))
        out["sim.seed"] = base + 1000 * run.repetition + int(round(10 * run.grasp_angle_deg))
    return out
