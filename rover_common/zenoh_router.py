"""A Zenoh router for a multi-machine lab: `python -m rover_common.zenoh_router`.

    python -m rover_common.zenoh_router --listen tcp/0.0.0.0:7447 [--connect tcp/OTHER:7447]

A router-mode Zenoh session (the same library as every process of the project, so no separate
`zenohd` binary is needed) that forwards publications between the sessions connected to it:
the SITL or the real rovers' companions, the mocap bridge and the GCS each connect to the router
(`--zenoh-connect tcp/ROUTER:7447`, `--zenoh-mode client` or peer) instead of to one another, so
no process needs to know where the others run (docs/LAB_NETWORK.md). Multicast scouting stays
off: endpoints are explicit. Prints `zenoh router ready listen=...` once listening; stops on
SIGINT/SIGTERM. Exit 2 on a bad flag, 1 if the session cannot open (port in use).
"""
from __future__ import annotations

import json
import signal
import sys
import threading

from .cli import ArgumentParser
from .zenoh_session import normalize_endpoint


def router_config(listen: list[str], connect: list[str]):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([normalize_endpoint(e) for e in listen]))
    conf.insert_json5("connect/endpoints", json.dumps([normalize_endpoint(e) for e in connect]))
    return conf


def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m rover_common.zenoh_router",
                       description="Zenoh router (router-mode session) for a multi-machine lab")
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447; "
                        "tcp/0.0.0.0:7447 for the lab network)")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="another router to connect to (repeatable)")
    a = p.parse_args(argv)
    listen = a.listen or ["tcp/127.0.0.1:7447"]
    import zenoh

    try:
        session = zenoh.open(router_config(listen, a.connect))
    except Exception as e:   # zenoh raises its own ZError (port in use, bad locator)
        print(f"zenoh router: error: cannot open the router session: {e}", file=sys.stderr, flush=True)
        return 1
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    print(f"zenoh router ready listen={','.join(normalize_endpoint(e) for e in listen)} "
          f"connect={','.join(a.connect) or '-'} zid={session.zid()}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    print("zenoh router stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
