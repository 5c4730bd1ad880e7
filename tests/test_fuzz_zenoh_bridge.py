"""Hostile truth payloads into a real `mocap-bridge` over loopback (property-based): the bridge
never crashes, counts every rejection by reason, and keeps publishing the genuine stream; the
decoder it uses never raises for any bytes."""
from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from mocap_bridge.bridge import parse_truth
from mocap_bridge.harness import BridgeProcess, Collector, client_session, truth_payload, wait_matched, warm_up
from rover_common.zenoh_session import TRUTH_SCHEMA, PayloadError, decode, truth_key

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10 ** 40), 10 ** 40) | st.floats() | st.text(max_size=20),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12)
truth_like = st.fixed_dictionaries(
    {"schema": st.just(TRUTH_SCHEMA)},
    optional={k: json_values for k in ("seq", "t", "x", "y", "yaw", "marker_x", "marker_y")})
hostile = st.one_of(
    st.binary(max_size=300),
    json_values.map(lambda v: json.dumps(v).encode()),
    truth_like.map(lambda d: json.dumps(d).encode()),
    st.sampled_from([b'{"schema":"rover.truth/1","t":1e400,"x":0,"y":0,"yaw":0}', b"[" * 100_000,
                     b'{"schema":"rover.truth/1","t":' + b"9" * 5000 + b',"x":0,"y":0,"yaw":0}',
                     b'{"schema":"rover.truth/1","seq":"abc","t":1,"x":0,"y":0,"yaw":0}',
                     b"{" + b" " * (1 << 20) + b"}"]))


@settings(max_examples=120, deadline=None)
@given(p=hostile)
def test_decoders_never_raise(p):
    r = parse_truth(p)
    assert isinstance(r, (str, tuple))
    try:
        decode(p, TRUTH_SCHEMA, ("t", "x", "y", "yaw"))
    except PayloadError as e:
        assert e.reason


@pytest.mark.integration
@settings(max_examples=1, deadline=None, phases=[Phase.generate], suppress_health_check=list(HealthCheck))
@given(batch=st.lists(hostile, min_size=200, max_size=200))
def test_bridge_process_survives_hostile_truth(tmp_path_factory, batch):
    import zenoh

    tmp = tmp_path_factory.mktemp("bridge_fuzz")
    sj = str(tmp / "stats.json")
    n = 200
    with BridgeProcess(["--source", "sitl", "--stats-interval", "0", "--name", "r1", "--preset", "clean"],
                       stats_json=sj) as b:
        s = client_session(b.endpoint)
        try:
            col = Collector(s, ["r1"])
            pub = s.declare_publisher(truth_key("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
            assert wait_matched(pub)
            # clean preset, receive_only: the bridge publishes every warm-up frame, seq 0 .. w - 1
            w = warm_up(pub, col, "r1", lambda k: truth_payload(k, -100.0 + 0.01 * k, 0.0, 0.0, 0.0))
            for i in range(n):
                pub.put(truth_payload(i, i / 100.0, 0.01 * i, 0.0, 0.0))
                pub.put(batch[i])

            def genuine():
                return sum(m["seq"] >= w for _, m in col.msgs["r1"])
            col.wait_for(lambda: genuine() >= n // 2, 30)
            col.wait_quiet(0.5, timeout=30)    # the rest drains (the rejections are counted)
            got = genuine()
            col.close()
        finally:
            s.close()
    assert b.returncode == 0, b.stderr_text
    assert "Traceback" not in b.stderr_text
    st_ = b.stats()
    rej = st_["totals"]["rejected"]
    assert sum(rej.values()) >= 1 and "internal_error" not in rej, rej
    assert got >= n // 2            # the genuine stream goes on (hostile frames may reset or decimate it)
