"""The Zenoh lab profile on loopback with certificates made here: mutual TLS keeps peers without a
lab certificate out, and the access control accepts poses only from the mocap-bridge certificate.
Real zenoh sessions, and a real `rover-gcs run` that an intruder tries to steer."""
import json
import math
import socket
import time

import pytest

pytest.importorskip("cryptography")

from rover_common.procs import Child, command
from gcs.paths import make_path
from rover_common.zenoh_lab import make_lab_certs, write_lab_config
from rover_common.zenoh_session import (POSE_SCHEMA, ZenohConfigError, ZenohEndpoints, encode,
                                        free_tcp_port, open_session, pose_key)

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    make_lab_certs(d, ("gcs", "mocap-bridge", "rover-sitl", "intruder"))
    other = tmp_path_factory.mktemp("other_ca")
    make_lab_certs(other, ("mocap-bridge",))     # right name, wrong CA
    return d, other


def _session(tmp_path, role, certs_dir, **ep):
    cfg = write_lab_config(tmp_path / f"{role}-{time.monotonic_ns()}.json5", role, certs_dir)
    return open_session(ZenohEndpoints(config_file=str(cfg), **ep))


def _wait(pred, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _accepts(port: int) -> bool:
    """True if something listens on 127.0.0.1:`port` (a TCP connect, closed at once)."""
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def test_only_the_bridge_certificate_may_publish_poses(tmp_path, certs):
    lab, other = certs
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    gcs = _session(tmp_path, "gcs", lab, listen=(ep,))
    got: list[bytes] = []
    gcs.declare_subscriber(pose_key("r1"), lambda s: got.append(bytes(s.payload.to_bytes())))
    sessions = [gcs]
    try:
        bridge = _session(tmp_path, "mocap-bridge", lab, connect=(ep,))
        intruder = _session(tmp_path, "intruder", lab, connect=(ep,))      # lab CA, wrong role
        foreign = _session(tmp_path, "mocap-bridge", other, connect=(ep,))  # right role, other CA
        plain = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",)))
        sessions += [bridge, intruder, foreign, plain]
        # the bridge's poses arrive; keep publishing until the route is up
        assert _wait(lambda: (bridge.put(pose_key("r1"), b"bridge"), bool(got))[1], 10.0)
        for s, tag in ((intruder, b"intruder"), (foreign, b"foreign"), (plain, b"plain")):
            for _ in range(20):
                s.put(pose_key("r1"), tag)
        bridge.put(pose_key("r1"), b"bridge-last")
        assert _wait(lambda: b"bridge-last" in got)
        time.sleep(0.3)
        assert set(got) <= {b"bridge", b"bridge-last"}, set(got)
    finally:
        for s in sessions:
            s.close()


def test_bad_zenoh_config_is_one_line(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', transport: 42 }")
    with pytest.raises(ZenohConfigError) as e:
        open_session(ZenohEndpoints(config_file=str(bad)))
    assert "\n" not in str(e.value)
    with pytest.raises(ZenohConfigError):
        open_session(ZenohEndpoints(config_file=str(tmp_path / "missing.json5")))


def test_gcs_with_lab_profile_ignores_an_intruder(tmp_path, certs):
    """`rover-gcs run --zenoh-config`: an intruder with a lab certificate of another role
    publishes poses 0.6 m off; the run sees only the bridge's stream and ends normally."""
    lab, _ = certs
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    gcfg = write_lab_config(tmp_path / "gcs.json5", "gcs", lab)
    out = tmp_path / "res.json"
    gcs = Child("gcs", command("rover-gcs", "run", "--master", "none", "--dry-run", "--name", "r1",
                               "--zenoh-config", str(gcfg), "--zenoh-listen", ep, "--duration-s", "3",
                               "--run-dir", str(tmp_path / "run"), "--json", str(out), "--no-plots"))
    bridge = intruder = None
    try:
        # connect once the GCS listens (an earlier connect is retried only after a back-off)
        assert _wait(lambda: gcs.alive() and _accepts(port), 30.0), gcs.tail()
        bridge = _session(tmp_path, "mocap-bridge", lab, connect=(ep,))
        intruder = _session(tmp_path, "intruder", lab, connect=(ep,))
        x0, y0, yaw0 = make_path("sine").start_pose()
        t, seq = 0.0, 0
        end = time.monotonic() + 40
        while gcs.alive() and time.monotonic() < end:
            seq += 1
            t += 0.05
            f = {"schema": POSE_SCHEMA, "seq": seq, "t": t, "t_capture": None, "x": x0, "y": y0, "z": 0.0,
                 "yaw": yaw0, "valid": True, "src": "bridge-1"}
            bridge.put(pose_key("r1"), encode(f))
            intruder.put(pose_key("r1"), encode({**f, "y": y0 + 0.6, "t": t + 0.01, "src": "evil"}))
            time.sleep(0.02)
        gcs.p.wait(20)
    finally:
        gcs.stop()
        for s in (bridge, intruder):
            if s is not None:
                s.close()
    assert gcs.p.returncode == 0, gcs.tail()
    s = json.loads(out.read_text())
    assert s["exit_reason"] == "duration reached" and s["ok"]
    assert s["mocap_source"] == "bridge-1"
    assert "foreign_source" not in s["mocap_rejected_by_reason"], s["mocap_rejected_by_reason"]
    assert s["mocap_valid"] > 20 and math.isfinite(s["duration_s"])


@pytest.mark.e2e
def test_three_processes_drive_on_the_lab_profile(tmp_path, certs):
    """rover-sitl, mocap-bridge and rover-gcs, each with its lab --zenoh-config (mutual TLS and
    the access control), drive the SITL rover; a plain TCP peer gets nothing in."""
    from gcs.live.harness import Stack

    lab, _ = certs
    cfg = {r: str(write_lab_config(tmp_path / f"lab-{r}.json5", r, lab)) for r in ("gcs", "mocap-bridge", "rover-sitl")}
    with Stack(tmp_path / "stack", speedup=5.0, transport="tcp") as st:
        st.zep = f"tls/127.0.0.1:{st.zport}"
        st.start_sitl(extra=("--zenoh-config", cfg["rover-sitl"]))
        st.start_bridge("clean", extra=("--zenoh-config", cfg["mocap-bridge"]))
        argv = command("rover-gcs", "run", "--master", st.gcs_conn, "--zenoh-config", cfg["gcs"],
                       "--zenoh-connect", st.zep, "--zenoh-listen", f"tls/127.0.0.1:{st.gcs_zport}",
                       "--name", st.name, "--path", st.path, "--duration-s", "6", "--speedup", "5",
                       "--run-dir", str(st.gcs_dir), "--json", str(st.gcs_json), "--profile", "sitl", "--no-plots")
        st.gcs = st.kids.add(Child("gcs", argv, st.dir / "gcs.log", echo=False))
        plain = open_session(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{st.gcs_zport}", f"tcp/127.0.0.1:{st.zport}")))
        try:
            end = time.monotonic() + 60
            k = 0
            while st.gcs.alive() and time.monotonic() < end:
                k += 1
                plain.put(pose_key(st.name), encode({"schema": POSE_SCHEMA, "seq": k, "t": 0.0, "x": 0.0, "y": 0.6,
                                                     "yaw": 0.0, "valid": True}))
                time.sleep(0.02)
        finally:
            plain.close()
        code = st.wait_gcs(30)
        s = st.gcs_summary()
    assert code == 0, s.get("exit_reason")
    assert s["exit_reason"] == "duration reached" and s["mocap_conflict"] is None
    assert s["mocap_source"] and s["mocap_valid"] > 20 and s["rmse_lateral"] is not None
    assert s["rmse_lateral"] < 0.1 and s["progress_m"] > 0.5
