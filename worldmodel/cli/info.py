"""``worldmodel info``: describe recordings (channels, counts, duration, metadata, faults), as text or JSON."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_info(sub) -> None:
    p = sub.add_parser("info", help="describe recordings: channels, counts, duration, metadata, faults",
                       description="Describe one recording, or every recording in a folder.")
    p.add_argument("path", type=Path, help="an .mcap file or a folder of them")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--all", action="store_true", help="for a folder, list every run (default: the first 20)")
    p.add_argument("--obs", nargs="+", default=None, metavar="TOPIC.FIELD",
                   help="with --action: say how these field paths align to one clock (what was held, how old)")
    p.add_argument("--action", nargs="+", default=None, metavar="TOPIC.FIELD", help="action field paths (--obs)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="with --obs: the clock (default: the slowest observation topic's median rate)")


def _describe(rec) -> dict:
    """One run's description. Metadata keys the file leaves out are None (only ``format_version`` is required);
    ``samples`` and the sample period come from the channels where the metadata has no ``steps`` or
    ``sample_period_s``."""
    meta = rec.metadata
    observed = [c for c in rec.channels.values() if c.role == "observation"] or list(rec.channels.values())
    samples = len(observed[0]) if observed else 0
    period = meta.get("sample_period_s")
    if period is None and any(len(c) > 1 for c in rec.channels.values()):
        period = rec.sample_period_s
    return {
        "path": rec.path, "format_version": meta.get("format_version"), "plant": meta.get("plant"),
        "run_index": meta.get("run_index"), "seed": meta.get("seed"), "steps": meta.get("steps"),
        "samples": meta.get("steps", samples), "sample_period_s": period, "duration_s": rec.duration_s,
        "policy": meta.get("policy"),
        "faults": meta.get("faults", []), "truncated": rec.truncated, "damaged": rec.damaged,
        "warnings": rec.warnings,
        "channels": [{"topic": t, "schema": rec.schemas.get(t, ""), "messages": n,
                      "role": rec.channels[t].role if t in rec.channels else None,
                      "fields": ({f.name: {"unit": f.unit, "shape": list(f.shape)} for f in rec.channels[t].spec.fields}
                                 if t in rec.channels else None)} for t, n in sorted(rec.message_counts.items())],
        "events": [{k: v for k, v in e.items() if k != "topic"} for e in rec.events],
        "return": next((float(c.data["reward"].sum()) for c in rec.channels.values() if c.role == "reward"), None),
        "versions": meta.get("versions", {}),
    }


def _plant(d: dict) -> str:
    """The run's ``plant``, "unknown" where the metadata does not name one."""
    return "unknown" if d["plant"] is None else str(d["plant"])


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.2f} h"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.1f} s"


def _print_run(d: dict) -> None:
    print(f"{d['path']}")
    known = "".join(f"  {k} {d[key]}" for k, key in (("run", "run_index"), ("seed", "seed"), ("policy", "policy"))
                    if d[key] is not None)
    print(f"  plant {_plant(d)}{known}  format {d['format_version']}")
    period = f" every {d['sample_period_s']:g} s" if d["sample_period_s"] is not None else ""
    print(f"  {d['samples']} steps{period}, duration {_duration(d['duration_s'])}"
          + ("  (TRUNCATED)" if d["truncated"] else "")
          + (f"  (DAMAGED: {len(d['damaged'])} span(s) left out)" if d["damaged"] else ""))
    print("  channels:")
    for c in d["channels"]:
        fields = ", ".join(f"{n}{'[' + 'x'.join(map(str, f['shape'])) + ']' if f['shape'] else ''}"
                           f"{' ' + f['unit'] if f['unit'] else ''}" for n, f in (c["fields"] or {}).items())
        print(f"    {c['topic']:<16} {c['schema']:<26} {c['role'] or '':<12} {c['messages']:>6} msgs  {fields}")
    if d["return"] is not None:
        print(f"  return (sum of rewards): {d['return']:.4g}")
    if d["plant"] == "cstr" and d["faults"]:
        print("  faults:")
        for f in d["faults"]:
            target = f" on {f['sensor']}" if f["kind"].startswith("sensor") else ""
            print(f"    {f['kind']}{target} from t = {f['onset_min']:.2f} min, magnitude {f['magnitude']:.4g}")
    elif d["plant"] == "cstr":
        print("  faults: none")
    runaway = [e for e in d["events"] if e.get("kind") == "runaway"]
    if runaway:
        print(f"  runaway: T = {runaway[0]['magnitude']:.1f} K at t = {runaway[0]['t_s'] / 60:.2f} min")
    for w in d["warnings"]:
        print(f"  warning: {w}")


def cmd_info(args) -> int:
    from plants.recording import RecordingError, find, read

    if args.obs or args.action or args.rate is not None:
        return cmd_alignment(args)
    files = find(args.path)
    runs, errors, foreign = [], [], []
    for f in files:
        try:
            runs.append(_describe(read(f, check_finite=True, damaged="skip")))  # damaged spans: warnings
        except RecordingError as exc:
            other = _foreign(f)
            if other is not None:
                foreign.append(other)
                continue
            if len(files) == 1:
                raise
            errors.append(str(exc))
    campaign = _campaign(args.path, runs) if args.path.is_dir() and runs else None
    if args.json:
        one = runs[0] if runs else (foreign[0] if foreign else None)
        print(json.dumps({"runs": runs, "foreign": foreign, "errors": errors, "campaign": campaign}
                         if args.path.is_dir() else one, indent=1, default=str))
    elif not args.path.is_dir():
        _print_run(runs[0]) if runs else _print_foreign(foreign[0])
    else:
        if runs or not foreign:
            _print_folder(args.path, runs, errors, args.all)
        elif errors:
            print(f"{args.path}: {len(foreign)} MCAP files without a worldmodel metadata record, {len(errors)} "
                  f"unreadable")
        for other in foreign:
            _print_foreign(other)
        _print_campaign(args.path, campaign)
    warnings = [w for r in runs for w in r["warnings"]] + [w for o in foreign for w in o["warnings"]]
    if errors:
        print(f"worldmodel info: error: {len(errors)} unreadable file(s), first: {errors[0]}", file=sys.stderr)
    elif warnings:
        more = f" (and {len(warnings) - 1} more)" if len(warnings) > 1 else ""
        print(f"worldmodel info: warning: {warnings[0]}{more}", file=sys.stderr)
    return 1 if errors or warnings else 0


def _foreign(path: Path) -> dict | None:
    """The description of an MCAP file without this project's metadata record (a ROS 2 bag, another writer's
    log): its topics with their numeric field paths; None for a worldmodel recording or an unreadable file."""
    from dataclasses import asdict

    from plants.recording import RecordingError
    from plants.recording.foreign import survey

    try:
        s = survey(path)
    except RecordingError:
        return None
    if s.worldmodel or (not s.topics and (s.truncated or s.damaged)):
        return None
    duration = (s.end_ns - s.start_ns) / 1e9 if s.start_ns is not None else 0.0
    warnings = [f"{path}: damaged {d}; left out" for d in s.damaged]
    if s.truncated:
        warnings.append(f"{path} is truncated (incomplete write); its complete records are listed")
    return {"path": str(path), "foreign": True, "profile": s.profile, "library": s.library,
            "messages": sum(t.messages for t in s.topics), "duration_s": duration, "start_ns": s.start_ns,
            "topics": [asdict(t) for t in s.topics], "example": _example(path, s.topics), "truncated": s.truncated,
            "damaged": s.damaged, "warnings": warnings}


_ACTION_WORDS = ("cmd", "command", "action", "control", "setpoint", "input")


def _example(path: Path, topics) -> str:
    """A train command line choosing fields of this file: observations from the topics that do not look like
    commands, the action from one that does."""
    def pick(t):  # a real-valued field first (Float64MultiArray: data, not layout.data_offset)
        ok = [f for f in t.fields if f.size != 0]
        return next((f.path for f in ok if f.type in ("float64", "float32", "double", "float", "number")),
                    ok[0].path if ok else None)

    first = {t.topic: pick(t) for t in topics if pick(t) is not None}
    usable = [t for t in topics if t.topic in first]
    action = next((t.topic for t in usable if any(w in t.topic.lower() for w in _ACTION_WORDS)), None)
    obs = [f"{t.topic}.{first[t.topic]}" for t in usable if t.topic != action][:3] or ["TOPIC.FIELD"]
    act = f"{action}.{first[action]}" if action else "TOPIC.FIELD"
    return f"worldmodel train {path} --obs {' '.join(obs)} --action {act} --out RUN"


def _print_foreign(d: dict) -> None:
    print(d["path"])
    who = " ".join(x for x in (d["profile"] and f"profile {d['profile']}", d["library"] and f"written by "
                                                                                          f"{d['library']}") if x)
    print(f"  MCAP file without a worldmodel metadata record{': ' + who if who else ''}")
    print(f"  {len(d['topics'])} topics, {d['messages']} messages, duration {_duration(d['duration_s'])}"
          + ("  (TRUNCATED)" if d["truncated"] else "")
          + (f"  (DAMAGED: {len(d['damaged'])} span(s) left out)" if d["damaged"] else ""))
    print("  topics (numeric field paths [array size]):")
    for t in d["topics"]:
        rate = f"{t['rate_hz']:.4g} Hz" if t["rate_hz"] else "-"
        stamp = "  header.stamp" if t["has_header_stamp"] else ""
        print(f"    {t['topic']:<20} {t['schema_name']:<30} {t['schema_encoding']}/{t['message_encoding']:<10} "
              f"{t['messages']:>7} msgs {rate:>10}{stamp}")
        fields = ", ".join(f["path"] + ("" if f["size"] == 1 else f"[{'?' if f['size'] is None else f['size']}]")
                           + f" {f['type']}" for f in t["fields"])
        print(f"      {fields or t['note'] or 'no numeric fields'}")
    print(f"  choose fields with: {d['example']}")
    for w in d["warnings"]:
        print(f"  warning: {w}")


def _campaign(path: Path, runs: list[dict]) -> dict | None:
    """A folder's campaign when it is incomplete: {"runs", "missing", "writers"}; the writers (live holders of the
    folder, plants.lock) also when it is complete."""
    from plants.campaign_files import missing_runs
    from plants.lock import describe, holders
    from plants.recording import RecordingError
    from plants.recording.own.peek import peek

    try:
        gaps = missing_runs([peek(r["path"]).metadata for r in runs])
    except (RecordingError, OSError):  # changed since it was read: no verdict
        gaps = None
    writers = [describe(h) for h in holders(path)]
    if gaps is None and not writers:
        return None
    return {**(gaps or {"runs": None, "missing": []}), "writers": writers}


def _print_campaign(path: Path, campaign: dict | None) -> None:
    if campaign is None:
        return
    for w in campaign["writers"]:
        print(f"  being written by {w}")
    missing = campaign["missing"]
    if missing:
        shown = ", ".join(map(str, missing[:20])) + (f", ... ({len(missing) - 20} more)" if len(missing) > 20 else "")
        print(f"  incomplete campaign: {len(missing)} of its {campaign['runs']} runs missing (run indices {shown}); "
              f"the same 'worldmodel simulate' command with --resume completes it")


def _print_folder(path, runs, errors, show_all) -> None:
    from collections import Counter

    print(f"{path}: {len(runs)} recordings" + (f", {len(errors)} unreadable" if errors else ""))
    if not runs:
        return
    first = runs[0]
    total = sum(c["messages"] for r in runs for c in r["channels"])
    print(f"  plant {_plant(first)}, format {first['format_version']}, {total} messages, "
          f"{_duration(sum(r['duration_s'] for r in runs))} simulated")
    print("  channels: " + ", ".join(f"{c['topic']} ({c['schema']})" for c in first["channels"]))
    policies = Counter(str(r["policy"]) for r in runs if r["policy"] is not None)
    if policies:
        print("  policies: " + ", ".join(f"{k} {v}" for k, v in sorted(policies.items())))
    if first["plant"] == "cstr":
        fault_kinds = Counter(f["kind"] for r in runs for f in r["faults"])
        print("  faults: " + (", ".join(f"{k} {v}" for k, v in sorted(fault_kinds.items())) or "none")
              + f"; runs without a fault {sum(not r['faults'] for r in runs)}")
        print(f"  runaways: {sum(any(e.get('kind') == 'runaway' for e in r['events']) for r in runs)}")
    returns = [r["return"] for r in runs if r["return"] is not None]
    if returns:
        print(f"  returns: mean {sum(returns) / len(returns):.4g}, min {min(returns):.4g}, max {max(returns):.4g}")
    shown = runs if show_all else runs[:20]
    for r in shown:
        if r["plant"] == "cstr":
            faults = ",".join(f["kind"] for f in r["faults"]) or "-"
            runaway = "runaway" if any(e.get("kind") == "runaway" for e in r["events"]) else ""
            what = f"faults {faults:<16} {runaway}"
        else:
            what = f"return {r['return']:.4g}" if r["return"] is not None else ""
        print(f"    {Path(r['path']).name}  {r['samples']} steps  {str(r['policy'] or '-'):<8} {what}"
              + (" TRUNCATED" if r["truncated"] else "") + (" DAMAGED" if r["damaged"] else ""))
    if len(runs) > len(shown):
        print(f"    ... {len(runs) - len(shown)} more (--all lists them)")


def cmd_alignment(args) -> int:
    """``info FILE --obs ... --action ... [--rate HZ]``: how the topics of each file align to one clock
    (``plants.recording.foreign.resample.alignment_summary``), as text or JSON."""
    from plants.recording import find
    from plants.recording.foreign.resample import alignment_summary

    from .args import usage_error

    if not args.obs or not args.action:
        raise usage_error("info", "give both --obs and --action field paths (and --rate HZ, optional) to see how "
                                  "they align")
    if args.rate is not None and not args.rate > 0:
        raise usage_error("info", f"--rate must be > 0 Hz, got {args.rate:g}")
    out = {str(f): alignment_summary(f, args.obs, args.action, args.rate) for f in find(args.path)}
    if args.json:
        print(json.dumps(out, indent=1, default=str))
        return 0
    for f, a in out.items():
        segs = a["segments"]
        print(f"{f}: aligned at {a['clock']}; {a['ticks']} ticks in {len(segs)} segment(s), {a['ticks_dropped']} "
              f"dropped (before every topic's first value, after one's last, or in a gap over {a['gap_periods']:g} "
              f"periods)")
        for i, g in enumerate(segs, 1):
            print(f"  segment {i}: {g['start_s']:.3f} to {g['end_s']:.3f} s, {g['ticks']} ticks, ends at {g['ends_at']}")
        for t, v in a["topics"].items():
            rate = f"{v['rate_hz']:.4g} Hz" if v["rate_hz"] else "no rate"
            print(f"  {t:<24} {v['role']:<12} {v['messages']:>6} msgs at {rate}, {v['used']} used; "
                  f"{v['held_share']:.1%} of ticks hold the previous tick's value; age median {v['age_median_s']:.3g} s, "
                  f"max {v['age_max_s']:.3g} s; stamps {v['stamps']}")
    return 0
