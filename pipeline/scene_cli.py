"""``ocm scene``: a scene folder's reference, revisits and history without the service
(:mod:`pipeline.scenes`). Wired into ``ocm`` by :func:`add_parser`."""

from __future__ import annotations

import json
import sys


def _cmd_init(args) -> int:
    from .scenes import init_scene
    from .cli import _load_config
    cfg = _load_config(args.config, {}) if args.config else None
    init_scene(args.dir, args.reference, poses=args.poses, config=cfg, label=args.label)
    print(f"scene in {args.dir}: reference {args.reference}")
    return 0


def _cmd_revisit(args) -> int:
    from .cli import _load_config, _progress_printer
    from .scenes import revisit
    cfg = _load_config(args.config, {}) if args.config else None
    progress, close = _progress_printer(args.quiet)
    try:
        entry = revisit(args.dir, args.rescan, poses=args.poses, compare_to=args.compare_to, config=cfg,
                        progress=progress)
    finally:
        close()
    if not args.quiet:
        s = entry["summary"]
        cache = entry.get("reference_cache") or {}
        print(f"visit {entry['visit']} (against visit {entry['baseline']}, {entry['compare_to']}): "
              f"{s['moved']} moved, {s['added']} added, {s['removed']} removed, {s['changed']} changed "
              f"in {entry['timings_s']['total']:.1f} s; reference products reused: "
              f"{', '.join(cache.get('hits', [])) or 'none'}; result in {args.dir}/{entry['result']}")
    return 0


def _cmd_promote(args) -> int:
    from .scenes import promote
    promote(args.dir, args.visit)
    print(f"visit {args.visit} is the reference of {args.dir}")
    return 0


def _cmd_history(args) -> int:
    from .scenes import history
    h = history(args.dir)
    if args.json:
        print(json.dumps(h, indent=1))
        return 0
    print(f"reference: visit {h['reference']['visit']}")
    print(" visit  against  moved added removed changed  total s")
    for v in h["visits"]:
        s = v["summary"]
        print(f" {v['visit']:>5}  {v['baseline']:>7}  {s['moved']:>5} {s['added']:>5} {s['removed']:>7} "
              f"{s['changed']:>7}  {v['timings_s'].get('total', 0):>7.1f}")
    print(f"{len(h['objects'])} tracked object(s)")
    for o in h["objects"]:
        path = ", ".join(f"{st['visit']}:{st['event']}" for st in o["states"])
        print(f" object {o['id']}: moved {o['moves']} time(s), {'present' if o['present'] else 'absent'} now; {path}")
    return 0


def add_parser(sub) -> None:
    """``ocm scene init|revisit|promote|history`` on the ``ocm`` subparsers."""
    sc = sub.add_parser("scene", help="a scene: one reference scan and its revisits, in a folder")
    ss = sc.add_subparsers(dest="scene_command", required=True)
    i = ss.add_parser("init", help="make a scene folder from its reference scan")
    i.add_argument("dir", help="the scene folder (new or empty)")
    i.add_argument("--reference", required=True, help="the reference scan (the formats of ocm detect)")
    i.add_argument("--poses", help="the reference's poses JSON (revisits without poses are rendered from them)")
    i.add_argument("--config", help="JSON configuration for the revisits (see `ocm config`)")
    i.add_argument("--label", help="free text kept with the scene")
    i.set_defaults(func=_cmd_init)
    r = ss.add_parser("revisit", help="compare a rescan to the scene's reference (or the previous visit)")
    r.add_argument("dir", help="the scene folder")
    r.add_argument("rescan", help="the new scan (need not be aligned: the alignment stage aligns it)")
    r.add_argument("--poses", help="the rescan's poses JSON (default: the reference's, if any)")
    r.add_argument("--compare-to", choices=["reference", "previous"], default="reference",
                   help="reference (default): the scene's reference, whose own work is cached; previous: the "
                   "last visit")
    r.add_argument("--config", help="JSON configuration (default: the scene's)")
    r.add_argument("--quiet", action="store_true", help="no progress, no summary")
    r.set_defaults(func=_cmd_revisit)
    p = ss.add_parser("promote", help="make a revisit the scene's reference (the history is kept)")
    p.add_argument("dir", help="the scene folder")
    p.add_argument("visit", type=int, help="the visit number (ocm scene history)")
    p.set_defaults(func=_cmd_promote)
    h = ss.add_parser("history", help="every visit in order and the tracked objects")
    h.add_argument("dir", help="the scene folder")
    h.add_argument("--json", action="store_true", help="as JSON (visits, tracked objects with their states)")
    h.set_defaults(func=_cmd_history)


if __name__ == "__main__":   # pragma: no cover
    sys.exit("use `ocm scene`")
