"""``zforce replay``: republish a recorded log onto the bus.

Messages go out on their recorded keys (or under another run name with ``--run``), in log order,
paced by their recorded receive times scaled by ``--rate``, or as fast as the bus takes them with
``--fast``. Trajectories and weights go out reliable with blocking congestion control, as live.
"""

from __future__ import annotations

import logging
import time

from common.bus import ROOT, Bus
from common.config import BusConfig
from common.recording import kind_for_key, read_log

log = logging.getLogger(__name__)


def _rename(key: str, run: str | None) -> str:
    if run is None:
        return key
    parts = key.split("/")
    if len(parts) >= 2 and parts[0] == ROOT:
        parts[1] = run
    return "/".join(parts)


def replay(args) -> int:
    if args.rate <= 0:
        raise SystemExit("--rate must be > 0")
    reader = read_log(args.file)
    first = None
    for message in read_log(args.file):
        first = message.log_time_ns
        break
    if first is None:
        print("zforce replay: the log holds no messages")
        return 1
    start_ns = first + int(args.start * 1e9) if args.start is not None else None
    end_ns = first + int(args.end * 1e9) if args.end is not None else None
    reader = read_log(args.file, topics=args.topic or None, start_ns=start_ns, end_ns=end_ns)
    bus = Bus(BusConfig(mode=args.mode, connect=args.connect, listen=args.listen), "replay")
    publishers: dict = {}
    sent = 0
    t_wall0 = time.monotonic()
    t_log0 = None
    try:
        time.sleep(0.5)  # let subscribers' declarations reach us before the first put
        for message in reader:
            if kind_for_key(message.key) == "alive":
                continue  # liveliness is a token, not a sample: it cannot be replayed as a put
            if not args.fast:
                t_log0 = message.log_time_ns if t_log0 is None else t_log0
                due = (message.log_time_ns - t_log0) / 1e9 / args.rate
                delay = due - (time.monotonic() - t_wall0)
                if delay > 0:
                    time.sleep(delay)
            key = _rename(message.key, args.run)
            if key not in publishers:
                publishers[key] = bus.publisher(key, reliable=kind_for_key(key) != "stats")
            publishers[key].put(message.payload)
            sent += 1
        time.sleep(0.5)  # let the last messages leave before the session closes
    finally:
        bus.close()
    note = " (the log was cut short; replayed up to the cut)" if reader.truncated else ""
    print(f"zforce replay: {sent} messages in {time.monotonic() - t_wall0:.1f} s{note}")
    return 0
