"""`rover-gcs check`, `run --dry-run`, SIGINT shutdown and refused set-ups against the real SITL
and bridge on loopback; config errors without processes."""
import json
import os
import signal
import subprocess
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from gcs.live.harness import Stack  # noqa: E402
from gcs.live.mavlink_client import read_tlog  # noqa: E402
from rover_common.procs import command  # noqa: E402

m = mavutil.mavlink


def gcs(*args, timeout=60):
    return subprocess.run(command("rover-gcs", *args), capture_output=True, text=True, timeout=timeout)


@pytest.mark.integration
def test_bad_config_and_flags_are_clear_errors(tmp_path):
    bad = tmp_path / "g.yaml"
    bad.write_text("gcs:\n  control_rate_hz: 10\n  bogus_key: 1\n")
    r = gcs("run", "--master", "none", "--dry-run", "--config", str(bad), "--run-dir", str(tmp_path / "r"))
    assert r.returncode == 2 and "bogus_key" in r.stderr
    r = gcs("run", "--master", "none", "--dry-run", "--controller", "nope", "--run-dir", str(tmp_path / "r2"))
    assert r.returncode != 0 and "nope" in (r.stderr + r.stdout)
    r = gcs("run", "--master", "none", "--run-dir", str(tmp_path / "r3"))
    assert r.returncode == 1 and "--dry-run" in r.stderr
    r = gcs("run", "--master", "none", "--dry-run", "--profile", "nosuch", "--run-dir", str(tmp_path / "r4"))
    assert r.returncode == 2 and "nosuch" in r.stderr


@pytest.mark.integration
def test_check_reports_and_dry_run_sends_nothing(tmp_path):
    with Stack(tmp_path, speedup=5, transport="tcp") as st:
        st.start_sitl()
        st.start_bridge("outliers")
        out = tmp_path / "check.json"
        r = gcs("check", "--master", st.gcs_conn, "--zenoh-connect", st.zep, "--name", st.name,
                "--listen", "2", "--speedup", "5", "--json", str(out))
        assert r.returncode == 0, r.stdout + r.stderr
        c = json.loads(out.read_text())
        assert c["ok"] and c["param_check"]["ok"]
        assert c["heartbeat"]["type"] == 10 and not c["heartbeat"]["armed"]
        assert c["firmware"]["major_inferred"] == 4 and c["firmware"]["version"]
        assert c["params"]["SYSID_MYGCS"] == 255
        assert c["mocap"]["frames"] > 5 and c["streams_hz_wall"]["HEARTBEAT"] > 0
        st.start_gcs(duration_s=3, extra=("--dry-run",))
        assert st.wait_gcs(40) == 0
        s = st.gcs_summary()
    assert s["dry_run"] and s["rc_overrides_sent"] == 0 and s["control_steps"] > 20
    msgs = read_tlog(s["tlog"])
    sent = {x.get_type() for x in msgs if x.get_srcSystem() == 255}
    assert "RC_CHANNELS_OVERRIDE" not in sent
    assert not any(x.get_type() == "COMMAND_LONG" and x.command == m.MAV_CMD_COMPONENT_ARM_DISARM for x in msgs)
    assert "overrides=0" in "\n".join(st.sitl.lines)        # the SITL saw none either


@pytest.mark.integration
def test_sigint_neutral_release_disarm_and_wrong_sysid_refused(tmp_path):
    with Stack(tmp_path, speedup=5, transport="udp") as st:
        st.start_sitl()
        st.start_bridge("clean")
        st.start_gcs(duration_s=60)
        assert st.wait_gcs_line("armed: driving", 30)
        time.sleep(1.0)
        st.gcs.p.send_signal(signal.SIGINT)          # Ctrl-C to the GCS process only
        code = st.wait_gcs(30)
        s = st.gcs_summary()
        assert code == 130 and "interrupted" in s["exit_reason"]
        msgs = read_tlog(s["tlog"])
        ov = [x for x in msgs if x.get_type() == "RC_CHANNELS_OVERRIDE"]
        assert ov[-1].chan1_raw == 0 and ov[-1].chan3_raw == 0
        assert any(x.chan3_raw == 1500 for x in ov[-6:])           # neutral before release
        disarm = [x for x in msgs if x.get_type() == "COMMAND_LONG" and x.command == m.MAV_CMD_COMPONENT_ARM_DISARM
                  and x.param1 == 0]
        assert disarm
        hb = [x for x in msgs if x.get_type() == "HEARTBEAT" and x.get_srcSystem() == 1]
        assert not (hb[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        # SYSID_MYGCS changed on the vehicle: a new run refuses to drive
        c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{st.tcp_port}", source_system=254)
        c.wait_heartbeat(timeout=10)
        c.mav.param_set_send(1, 1, b"SYSID_MYGCS", 1, m.MAV_PARAM_TYPE_REAL32)
        assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=5) is not None
        c.close()
        st.gcs_json = tmp_path / "second.json"
        st.gcs_dir = tmp_path / "second"
        st.start_gcs(duration_s=5)
        code2 = st.wait_gcs(30)
    assert code2 == 1
    assert "SYSID_MYGCS = 1" in "\n".join(st.gcs.lines)
    s2 = json.loads((tmp_path / "second.json").read_text())
    assert s2["rc_overrides_sent"] == 0     # refused before driving: nothing sent
