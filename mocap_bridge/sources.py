"""Pose sources of `mocap-bridge`: each one only puts raw items in the bridge's inbox."""
from __future__ import annotations

import threading
import time

from mocap_bridge.bridge import DONE, POSE, REJECT, TRUTH
from rover_common.zenoh_session import MAX_PAYLOAD_BYTES, truth_key


def start_sitl(session, names, inbox) -> list:
    """Subscribe `rover/<name>/truth` for each rover; the callbacks only enqueue."""
    subs = []
    put = inbox.put
    mono = time.monotonic
    for name in names:
        def cb(sample, _n=name):
            try:
                pl = sample.payload
                if len(pl) > MAX_PAYLOAD_BYTES:   # dropped on its length: no copy, no parse
                    put((REJECT, _n, "too_large", mono()))
                    return
                data = pl.to_bytes()
            except Exception:  # a payload we cannot even read is a counted rejection
                put((REJECT, _n, "bad_payload", mono()))
                return
            put((TRUTH, _n, data, mono()))
        subs.append(session.declare_subscriber(truth_key(name), cb))
    return subs


class ReplaySource(threading.Thread):
    """Replays a contract pose log (contracts section 5) at `speed` x the recorded rate.

    Each row becomes one pose sample of every named rover, its log `t` the sample time, its row
    index the frame number (`full` metadata). Speed 0 sends as fast as possible. NaN rows are
    passed on and counted as non-finite by the bridge. With `subscribed` (a callable: whether
    every rover's pose key has a subscriber) the replay first waits until it is true, then
    `start_delay_s`: a log replayed to a consumer that has not subscribed yet loses its first
    rows (`tests/test_bridge_replay_robust.py` replays whole logs so).
    """

    SUBSCRIBED_POLL_S = 0.02

    def __init__(self, log, names, inbox, clocks, speed: float = 1.0, start_delay_s: float = 0.0,
                 subscribed=None):
        super().__init__(daemon=True, name="replay")
        self.log = log
        self.names = list(names)
        self.inbox = inbox
        self.clocks = clocks
        self.speed = speed
        self.start_delay_s = start_delay_s
        self.subscribed = subscribed
        self.stop = threading.Event()

    def run(self) -> None:
        lg = self.log
        while self.subscribed is not None and not self.subscribed():
            if self.stop.wait(self.SUBSCRIBED_POLL_S):
                return
        if self.start_delay_s > 0 and self.stop.wait(self.start_delay_s):
            return
        n = len(lg)
        put = self.inbox.put
        mono = time.monotonic
        ts, xs, ys, yaws = lg.t.tolist(), lg.x.tolist(), lg.y.tolist(), lg.yaw.tolist()
        t0 = next((t for t in ts if t == t), 0.0)
        w0 = mono()
        for c in self.clocks.values():
            c.start(t0, w0)
        for i in range(n):
            if self.stop.is_set():
                return
            t = ts[i]
            if self.speed > 0 and t == t:
                delay = w0 + (t - t0) / self.speed - mono()
                if delay > 0 and self.stop.wait(delay):
                    return
            w = mono()
            for name in self.names:
                put((POSE, name, (t, xs[i], ys[i], yaws[i], 0.0, i, t), w))
        put((DONE, None, None, mono()))
