"""``zforce replay``: republish a recorded log onto the bus.

Messages go out on their recorded keys (or under another run name with ``--run``), in log order,
paced by their recorded receive times scaled by ``--rate``, or as fast as the bus takes them with
``--fast``. Trajectories and weights go out reliable with blocking congestion control, as live.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.recording import read_log
from zforce.common.topics import ROOT, kind_of

log = logging.getLogger(__name__)


def _rename(key: str, run: str | None) -> str:
    if run is None:
        return key
    parts = key.split("/")
    if len(parts) >= 2 and parts[0] == ROOT:
        parts[1] = run
    return "/".join(parts)


def _check_args(args) -> str | None:
    """What is wrong with the options, or None."""
    if not math.isfinite(args.rate) or args.rate <= 0:
        return f"--rate {args.rate}: must be a number > 0 (2 = twice as fast; --fast for no pacing)"
    for name in ("start", "end"):
        value = getattr(args, name)
        if value is not None and (not math.isfinite(value) or value < 0):
            return f"--{name} {value}: must be seconds >= 0 from the log's start"
    if args.start is not None and args.end is not None and args.end <= args.start:
        return f"--end {args.end} must be after --start {args.start}"
    if args.run is not None and not (args.run and args.run.replace("-", "").replace("_", "").isalnum()):
        return f"--run {args.run!r}: letters, digits, '-' and '_' only (it is a key-expression segment)"
    path = Path(args.file)
    if not path.exists():
        return f"{path}: no such file or folder"
    if path.is_dir() and not any(path.glob("*.mcap")):
        return f"{path}: a folder with no .mcap files"
    return None


def replay_bus(args) -> BusConfig:
    """The replaying session: a peer by default; with --tls or --usrpwd a client of the router,
    publishing as ``--tls-role`` (the ACL lets it put only what that role may)."""
    secured = bool(args.tls or args.usrpwd)
    return BusConfig(mode=args.mode or ("client" if secured else "peer"), connect=args.connect, listen=args.listen,
                     tls_dir=str(Path(args.tls).resolve()) if args.tls else "",
                     tls_role=args.tls_role if args.tls else "",
                     usrpwd_file=str(Path(args.usrpwd).resolve()) if args.usrpwd else "")


def _wait_for_connection(bus: Bus, timeout_s: float) -> bool:
    """Wait until the session is connected to some router or peer (an endpoint given with
    --connect may take a moment, or be down)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = bus.session.info
        if list(info.routers_zid()) or list(info.peers_zid()):
            return True
        time.sleep(0.05)
    return False


def replay(args) -> int:
    problem = _check_args(args)
    if problem is not None:
        print(f"zforce replay: {problem}", file=sys.stderr)
        return 2
    first = None
    for message in read_log(args.file):
        first = message.log_time_ns
        break
    if first is None:
        print(f"zforce replay: {args.file} holds no messages", file=sys.stderr)
        return 1
    start_ns = first + int(args.start * 1e9) if args.start is not None else None
    end_ns = first + int(args.end * 1e9) if args.end is not None else None
    reader = read_log(args.file, topics=args.topic or None, start_ns=start_ns, end_ns=end_ns)
    bus = Bus(replay_bus(args), "replay")
    publishers: dict = {}
    sent = 0
    try:
        if args.connect and not _wait_for_connection(bus, 10.0):
            log.warning("not connected to %s after 10 s; publishing anyway", ", ".join(args.connect))
        time.sleep(0.5)  # let subscribers' declarations reach us before the first put
        # Pacing starts now, after the wait above: the first message goes out at once and each
        # later one (log_time - first log_time) / rate seconds after it.
        t_wall0 = time.monotonic()
        t_log0 = None
        for message in reader:
            if kind_of(message.key) == "alive":
                continue  # liveliness is a token, not a sample: it cannot be replayed as a put
            if not args.fast:
                t_log0 = message.log_time_ns if t_log0 is None else t_log0
                due = (message.log_time_ns - t_log0) / 1e9 / args.rate
                delay = due - (time.monotonic() - t_wall0)
                if delay > 0:
                    time.sleep(delay)
            key = _rename(message.key, args.run)
            if key not in publishers:
                publishers[key] = bus.publisher(key, reliable=kind_of(key) != "stats")
            publishers[key].put(message.payload)
            sent += 1
        elapsed = time.monotonic() - t_wall0
        time.sleep(0.5)  # let the last messages leave before the session closes
    finally:
        bus.close()
    note = " (the log was cut short; replayed up to the cut)" if reader.truncated else ""
    print(f"zforce replay: {sent} messages in {elapsed:.1f} s{note}")
    if sent == 0:
        print("zforce replay: no message matched --topic/--start/--end", file=sys.stderr)
        return 1
    return 0
