"""``kneenav serve``: the OpenIGTLink navigation server for trackers and 3D Slicer."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="run the OpenIGTLink navigation server (trackers, 3D Slicer)",
        description=(
            "Serve a navigation session over OpenIGTLink. Receives StylusTipToReference (or "
            "StylusToReference with a stylus-pivot calibration) and ReferenceToTracker "
            "TRANSFORMs, POINTs and STRING commands (collect <region>, landmark <name>, pivot "
            "start|stop, stylus-pivot start|stop, register, quality, verify, status, reset, "
            "save); sends, only for an accepted registration, AtlasToReference and "
            "ResectionToReference TRANSFORMs and the AtlasModel, DigitizedPoints, "
            "ResectionPlane, MechanicalAxis and APAxis POLYDATA, and always KneenavStatus / "
            "KneenavQuality / KneenavError STRINGs. Coordinates: femur reference frame, mm "
            "(the README's device table). With --tracker it also connects to a PlusServer as "
            "a client and takes the stylus and reference TRANSFORMs from it."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--port", type=int, default=18944, help="TCP port (0: any free port)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default localhost only; 0.0.0.0 exposes it)")
    p.add_argument("--atlas", metavar="MESH", help="atlas femur mesh (default: embedded atlas)")
    p.add_argument("--side", choices=("left", "right"),
                   help="operated side (default: the session's, else the atlas's)")
    p.add_argument("--session", metavar="FILE",
                   help="session file: reopened if it exists, else created; every change is "
                        "on disk (an fsync'd journal line, FILE.journal) before it is "
                        "acknowledged; one server at a time may hold it (FILE.lock)")
    p.add_argument("--model", choices=("affine", "rigid"), default="affine")
    t = p.add_argument_group(
        "tracker (PlusServer)",
        "connect as an OpenIGTLink client to a tracker server (PlusServer) and take the stylus "
        "and femur-marker TRANSFORMs from it, reconnecting with back-off when it drops; Slicer "
        "still connects to --port")
    t.add_argument("--tracker", metavar="HOST:PORT", default=argparse.SUPPRESS,
                   help="the tracker's OpenIGTLink server, e.g. localhost:18945 (without it, "
                        "tracker data come from clients of --port); refused when it is this "
                        "machine and --port; a HOST that does not resolve yet is accepted "
                        "(the link retries)")
    t.add_argument("--stylus-device", metavar="NAME", default=argparse.SUPPRESS,
                   help="PLUS transform giving the stylus tip in the femur reference frame "
                        "(default StylusTipToReference)")
    t.add_argument("--stylus-marker-device", metavar="NAME", default=argparse.SUPPRESS,
                   help="instead of a calibrated tip, take this PLUS transform (the stylus "
                        "marker in the reference frame, e.g. StylusToReference) and calibrate "
                        "the tip with 'stylus-pivot start|stop'")
    t.add_argument("--reference-device", metavar="NAME", default=argparse.SUPPRESS,
                   help="PLUS transform giving the femur reference marker in the camera frame "
                        "(default ReferenceToTracker)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..atlas import load_atlas, load_default_atlas
    from ..errors import KneenavError
    from ..navigation.igtl import NavigationServer
    from ..navigation.session import NavigationSession

    if not 0 <= args.port <= 65535:
        raise KneenavError(f"--port must be 0-65535, got {args.port}")
    tracker = _tracker_options(args)
    atlas = load_atlas(args.atlas) if args.atlas else load_default_atlas()
    if atlas.landmarks is None:
        from ..anatomy.detection import detect_landmarks

        atlas = type(atlas)(atlas.surface, detect_landmarks(atlas.surface), atlas.name)
    path = Path(args.session) if args.session else None
    if path is not None and path.exists():
        session = NavigationSession.open(path, atlas)
        if args.side and args.side != session.side:
            raise KneenavError(f"{path} is a {session.side} session; --side {args.side} conflicts")
        print(f"reopened {path} (revision {session.revision}): {session.status()}")
    else:
        side = args.side or atlas.landmarks.side
        session = NavigationSession(atlas, side, path, model=args.model)
    try:
        server = NavigationServer(session, port=args.port, host=args.host, log=_log,
                                  warm_up=True).start()
        _log(f"kneenav navigation server on {args.host}:{server.port} (atlas {atlas.name}, "
             f"{session.side} femur); Ctrl-C to stop")
        link = None
        if tracker is not None:
            from ..navigation.tracker import TrackerClient

            host, port, names = tracker
            link = TrackerClient(server, host, port, log=_log, **names).start()
        try:
            server.serve_forever()
        finally:
            if link is not None:
                link.stop()
                _log(link.status().summary())
    finally:
        session.close()
    return 0


def _log(text: str) -> None:
    print(text, flush=True)  # flushed: the log is read live (pipes, journald)


def _tracker_options(args):
    """(host, port, device names) for --tracker, or None; device names need --tracker."""
    from ..errors import KneenavError
    from ..navigation.tracker import device_map, is_this_machine, parse_address

    names = {k: getattr(args, k) for k in ("stylus_device", "stylus_marker_device",
                                            "reference_device") if hasattr(args, k)}
    if not hasattr(args, "tracker"):
        if names:
            raise KneenavError("--stylus-device / --stylus-marker-device / --reference-device "
                               "name PLUS transforms: give --tracker HOST:PORT too")
        return None
    device_map(**names)  # checked before the atlas loads
    host, port = parse_address(args.tracker)
    # by address, not by name (the hostname resolves to this machine too); a host that does
    # not resolve now is accepted: the link retries it with back-off until PLUS is up
    if port == args.port and (host == args.host or is_this_machine(host, args.host)):
        raise KneenavError(f"--tracker {host}:{port} is this server's own port ({host} is this "
                           "machine): give PlusServer's port (e.g. 18945) or move --port")
    return host, port, names
