"""Watch a running darhp service: subscribe to its status key over zenoh and print it.

The service publishes a JSON status (flight state, plan age, counters, failsafes) as a
std_msgs/String on ``status`` (under ``[comms] namespace``). This opens a zenoh session
with the same config the service uses and prints each status it receives.

    darhp demo &                         # or darhp run on the drone
    python examples/watch_status.py --count 5
    python examples/watch_status.py --config /etc/darhp/darhp.toml
"""

from __future__ import annotations

import argparse
import queue
import sys

import zenoh

from darhp.comms import codec
from darhp.comms.config import load_comms_config, with_namespace
from darhp.comms.errors import DecodeError
from darhp.comms.session import open_session


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="the service's TOML file ([comms] is read)")
    ap.add_argument("--namespace", default=None, help="override [comms] namespace")
    ap.add_argument("--count", type=int, default=0, help="stop after this many (0: until Ctrl-C)")
    ap.add_argument(
        "--timeout", type=float, default=30.0, help="give up after this long without one [s]"
    )
    args = ap.parse_args()

    cfg = with_namespace(load_comms_config(args.config), args.namespace)
    got: queue.Queue[dict] = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:  # runs on a zenoh thread
        try:
            got.put(codec.decode_status(sample.payload.to_bytes()))
        except DecodeError as exc:
            print(f"undecodable status: {exc}", file=sys.stderr)

    with open_session(cfg) as session:
        sub = session.declare_subscriber(cfg.key("status"), on_sample)
        print(f"listening on {cfg.key('status')!r}", file=sys.stderr)
        seen = 0
        try:
            while args.count == 0 or seen < args.count:
                try:
                    status = got.get(timeout=args.timeout)
                except queue.Empty:
                    print(f"no status within {args.timeout:.0f} s", file=sys.stderr)
                    return 1
                seen += 1
                fields = ", ".join(f"{k}={status[k]}" for k in ("state", "reason") if k in status)
                print(f"[{seen}] {fields or status}")
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
