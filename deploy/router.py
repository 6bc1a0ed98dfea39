"""``zforce router``: a Zenoh router in a Python session (no zenohd binary needed).

Across machines, run it on the learner's host; every other process connects to it with
``--connect tcp/<host>:7447``.
"""

from __future__ import annotations

import logging
import time

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.process import StopFlag

log = logging.getLogger(__name__)


def run_router(listen: list[str], connect: list[str]) -> int:
    stop = StopFlag()
    bus = Bus(BusConfig(mode="router", listen=listen, connect=connect), "router")
    log.info("router %s listening on %s", bus.session.info.zid(), ", ".join(listen))
    print(f"zforce router listening on {', '.join(listen)}", flush=True)
    try:
        while not stop:
            time.sleep(0.1)
    finally:
        bus.close()
    return 0
