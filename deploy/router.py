"""``zforce router``: a Zenoh router in a Python session (no zenohd binary needed).

Across machines, run it on the learner's host; every other process connects to it with
``--connect tcp/<host>:7447``. With ``--tls DIR`` it speaks mutual TLS only (``tls/...``
endpoints, certificates from ``zforce certs``) and enforces the access control that
deploy/security.py derives from the role certificates in DIR: every other process must then be
its client (``--mode client``, which ``--tls`` implies), so that all traffic passes its ACL.
With ``--usrpwd FILE`` (user:password lines) it admits only those users, with the same ACL by
user name.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.process import StopFlag

log = logging.getLogger(__name__)


def router_access_control(bus: BusConfig) -> dict | None:
    """The ACL a secured router enforces (None for a plain one): subjects from the role
    certificates' common names in ``bus.tls_dir``, or from the users of ``bus.usrpwd_file``."""
    from zforce.deploy.security import access_control, certificate_names, usrpwd_users

    if bus.tls_dir:
        return access_control(certificate_names(Path(bus.tls_dir)))
    if bus.usrpwd_file:
        return access_control(usrpwd_users(Path(bus.usrpwd_file)), by="usernames")
    return None


def run_router(bus_config: BusConfig) -> int:
    stop = StopFlag()
    acl = router_access_control(bus_config)
    bus = Bus(bus_config, "router", acl)
    listen = ", ".join(bus_config.listen)
    log.info("router %s listening on %s", bus.session.info.zid(), listen)
    if acl is not None:
        log.info("access control on for %s", ", ".join(s[k][0] for s in acl["subjects"] for k in s if k != "id"))
    print(f"zforce router listening on {listen}" + (" (access control on)" if acl else ""), flush=True)
    try:
        while not stop:
            time.sleep(0.1)
    finally:
        bus.close()
    return 0
