"""Side-by-side probe of two rover-sitl binaries (not a test): heartbeat gaps and real-time
factor under PARAM_SET / PARAM_REQUEST_LIST / COMMAND_LONG floods, and what PARAM_SET
SIM_C_SIGMA=1e30 does.

    .venv/bin/python tests/probe_sitl_floods.py OLD/.venv/bin/rover-sitl NEW/.venv/bin/rover-sitl
"""
import os, socket, subprocess, sys, tempfile, time
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
M = mavutil.mavlink

def run(binary, kind, seconds=4.0):
    d = tempfile.mkdtemp()
    p = subprocess.Popen([binary, "--params", d + "/p.parm", "--wipe", "--no-zenoh", "--tcp", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = p.stdout.readline()
    port = int(ready.split("tcp=")[1].split()[0])
    w = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=250)
    w.wait_heartbeat(timeout=10)
    fl = socket.create_connection(("127.0.0.1", port)); fl.setblocking(False)
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    if kind == "PARAM_SET":
        batch = [M.MAVLink_param_set_message(1, 1, b"FS_TIMEOUT", 1 + k / 100, 9) for k in range(50)]
    elif kind == "PARAM_REQUEST_LIST":
        batch = [M.MAVLink_param_request_list_message(1, 1)] * 50
    elif kind == "COMMAND_LONG":
        batch = [M.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)] * 50
    else:
        batch = []
    data = b"".join(m.pack(mav) for m in batch)
    def boot():
        ts1 = time.monotonic_ns(); w.mav.timesync_send(0, ts1)
        end = time.time() + 10
        while time.time() < end:
            r = w.recv_match(type="TIMESYNC", blocking=True, timeout=0.5)
            if r is not None and r.ts1 == ts1 and r.tc1: return r.tc1 * 1e-9
        return float("nan")
    b0, w0 = boot(), time.monotonic()
    last = time.monotonic(); worst = 0.0; end = last + seconds
    while time.monotonic() < end:
        if data:
            try: fl.send(data)
            except BlockingIOError: pass
            try:
                while fl.recv(65536): pass
            except BlockingIOError: pass
        while True:
            m = w.recv_match(type="HEARTBEAT", blocking=False)
            if m is None: break
            if m.get_srcSystem() == 1:
                now = time.monotonic(); worst = max(worst, now - last); last = now
    worst = max(worst, time.monotonic() - last)
    b1, w1 = boot(), time.monotonic()
    fl.close(); w.close()
    p.terminate()
    try: p.communicate(timeout=10)
    except subprocess.TimeoutExpired: p.kill(); p.communicate()
    return worst, (b1 - b0) / (w1 - w0)

def floods(old, new):
    for kind in ["none", "PARAM_SET", "PARAM_REQUEST_LIST", "COMMAND_LONG"]:
        for name, b in (("main", old), ("branch", new)):
            gap, rtf = run(b, kind)
            print(f"{kind:20s} {name:7s} max_heartbeat_gap_s={gap:6.2f} rtf={rtf:5.2f}", flush=True)


def hang(old, new):
    for name, b in (("main", old), ("branch", new)):
        d = tempfile.mkdtemp()
        p = subprocess.Popen([b, "--params", d + "/p.parm", "--wipe", "--no-zenoh", "--tcp", "0"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        port = int(p.stdout.readline().split("tcp=")[1].split()[0])
        w = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255)
        w.wait_heartbeat(timeout=10)
        w.mav.param_set_send(1, 1, b"SIM_C_SIGMA", 1e30, 9)
        t0 = time.monotonic(); n = 0
        while time.monotonic() - t0 < 3:
            m = w.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcSystem() == 1: n += 1
        rss = int(open(f"/proc/{p.pid}/status").read().split("VmRSS:")[1].split()[0]) // 1024
        p.send_signal(2)
        try:
            p.communicate(timeout=3); sig = "exited on SIGINT"
        except subprocess.TimeoutExpired:
            p.kill(); p.communicate(); sig = "ignored SIGINT (killed)"
        print(f"{name}: heartbeats in 3 s after PARAM_SET SIM_C_SIGMA=1e30: {n}, RSS {rss} MiB, {sig}")


if __name__ == "__main__":
    hang(sys.argv[1], sys.argv[2])
    floods(sys.argv[1], sys.argv[2])
