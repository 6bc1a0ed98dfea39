"""Helper process for ``bench/weight_latency.py``: receive weights exactly as an actor does.

It subscribes to ``zforce/<run>/weights/policy`` with ``Bus.subscribe(key, capacity=4,
ring=True)`` (as ``actors/actor.py`` does), polls it with ``try_recv`` (every ``--poll-ms``; an
actor polls once per env step), decodes the payload with ``common.protocol.decode`` (which
checks the sha256) and adopts it with ``actors.behaviours.policy.PolicyBehaviour.offer_weights`` (safetensors load +
``load_state_dict``). For every message it writes one JSON line to ``--out``::

    {"kind", "version", "bytes", "lat_ns", "recv_ns", "created"}

``lat_ns`` = ``time.time_ns()`` after adoption - the weights' ``time_ns`` (set when the sender
encoded them), exactly the actor's ``adoption_latency_ms``; ``recv_ns`` is the same up to the
moment ``try_recv`` handed the sample over. ``kind = "tiny"`` is the baseline: a ~100-byte stats
message on the same key, timed after decode (nothing to adopt). A stats message with metric
``stop`` ends the process; so does ``--max-s``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--id", default="0")
    parser.add_argument("--out", required=True)
    parser.add_argument("--poll-ms", type=float, default=0.5)
    parser.add_argument("--max-s", type=float, default=300.0)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from zforce.actors.behaviours.policy import PolicyBehaviour
    from zforce.common.bus import Bus
    from zforce.common.config import BusConfig
    from zforce.common.protocol import ProtocolError, Stats, Weights, decode

    bus = Bus(BusConfig(mode="peer", connect=[args.connect]), args.run)
    behaviour: PolicyBehaviour | None = None
    held_config: dict | None = None
    poll_s = args.poll_ms / 1e3
    deadline = time.monotonic() + args.max_s
    try:
        sub = bus.subscribe(bus.topics.weights("policy"), capacity=4, ring=True)
        bus.token(bus.topics.alive("weightreceiver", args.id))
        with open(args.out, "w", buffering=1) as out:
            while time.monotonic() < deadline:
                received = sub.try_recv()
                if received is None:
                    time.sleep(poll_s)
                    continue
                try:
                    message = decode(received.payload)
                except ProtocolError as exc:
                    print(f"bad payload: {exc}", file=sys.stderr, flush=True)
                    continue
                if isinstance(message, Stats):
                    done = time.time_ns()
                    if message.metrics.get("stop"):
                        break
                    out.write(json.dumps({"kind": "tiny", "version": int(message.metrics.get("seq", -1)),
                                          "bytes": len(received.payload), "lat_ns": done - message.time_ns,
                                          "recv_ns": received.receive_time_ns - message.time_ns,
                                          "created": False}) + "\n")
                elif isinstance(message, Weights) and message.name == "policy":
                    created = behaviour is None or message.config != held_config
                    if created:  # a new model size: build it (the actor does this once, at start)
                        behaviour = PolicyBehaviour.from_learner(message, "cpu", 0)
                        held_config = message.config
                    else:
                        behaviour.offer_weights(message)
                    done = time.time_ns()
                    out.write(json.dumps({"kind": "weights", "version": message.version,
                                          "bytes": len(received.payload), "lat_ns": done - message.time_ns,
                                          "recv_ns": received.receive_time_ns - message.time_ns,
                                          "created": created}) + "\n")
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
