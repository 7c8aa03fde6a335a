"""A darhp-configured zenoh peer run as a child process by test_session.py.

Usage: python zenoh_peer_child.py NAME WELL_KNOWN_ENDPOINT
Opens ``comms.session.open_session`` with auto-discovery on the given well-known endpoint,
publishes ``disc/NAME`` every 50 ms and prints one JSON line per newly seen publisher name.
Exits when stdin closes.
"""

from __future__ import annotations

import json
import sys
import threading

from darhp.comms.config import CommsConfig, ZenohConfig
from darhp.comms.session import open_session


def main() -> int:
    name, endpoint = sys.argv[1], sys.argv[2]
    cfg = CommsConfig(zenoh=ZenohConfig(well_known_endpoint=endpoint, connect_retry_period_ms=200))
    seen: set[str] = set()
    lock = threading.Lock()
    stop = threading.Event()

    def on_sample(sample) -> None:
        who = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            if who not in seen:
                seen.add(who)
                print(json.dumps({"seen": who}), flush=True)

    with open_session(cfg) as session:
        print(json.dumps({"ready": name}), flush=True)
        sub = session.declare_subscriber("disc/**", on_sample)
        pub = session.declare_publisher(f"disc/{name}")

        def pump() -> None:
            while not stop.wait(0.05):
                pub.put(b"hello")

        t = threading.Thread(target=pump, daemon=True)
        t.start()
        sys.stdin.read()  # until the parent closes our stdin
        stop.set()
        t.join()
        sub.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
