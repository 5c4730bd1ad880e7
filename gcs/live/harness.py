"""Start the three real processes on loopback (free ports) for e2e tests and benches.

    with Stack(tmp_path, speedup=10, transport="udp") as st:
        st.start_sitl(); st.start_gcs(duration_s=20); st.start_bridge("outliers")
        code = st.wait_gcs(60)
        summary = st.gcs_summary()

The GCS is `rover-gcs run` as a subprocess (what users run). The SITL listens for zenoh; the
GCS listens on its own port and connects to the SITL (gossip then links the bridge to it).
"""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from rover_common.zenoh_session import free_tcp_port, free_udp_port

from rover_common.procs import Child, Children, command


class Stack:
    def __init__(self, run_dir: str | Path, speedup: float = 10.0, transport: str = "udp",
                 name: str = "rover0", seed: int = 1, path: str = "sine:amplitude=1,wavelength=8,length=32",
                 echo: bool = False):
        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.speedup, self.transport, self.name, self.seed, self.path = speedup, transport, name, seed, path
        self.echo = echo
        self.kids = Children()
        self.zport = free_tcp_port()
        self.zep = f"tcp/127.0.0.1:{self.zport}"
        self.tcp_port = free_tcp_port()
        self.udp_port = free_udp_port()
        self.gcs_zport = free_tcp_port()
        self.sitl = self.bridge = self.gcs = None
        self.gcs_dir = self.dir / "gcs"
        self.gcs_json = self.dir / "gcs_result.json"

    @property
    def gcs_conn(self) -> str:
        return (f"udpin:127.0.0.1:{self.udp_port}" if self.transport == "udp"
                else f"tcp:127.0.0.1:{self.tcp_port}")

    def start_sitl(self, extra: tuple[str, ...] = (), truth_hz: float = 20.0) -> Child:
        from gcs.paths import make_path

        x0, y0, yaw0 = make_path(self.path).start_pose()
        argv = command("rover-sitl", "--name", self.name, "--tcp", str(self.tcp_port), "--speedup",
                       f"{self.speedup:g}", "--seed", str(self.seed), "--zenoh-listen", self.zep, "--wipe",
                       "--params", str(self.dir / "sitl.parm"), "--start", f"{x0:.6f},{y0:.6f},{yaw0:.6f}",
                       "--truth-hz", f"{truth_hz:g}", *extra)
        if self.transport == "udp":
            argv += ["--udp-out", f"127.0.0.1:{self.udp_port}"]
        self.sitl = self.kids.add(Child("sitl", argv, self.dir / "sitl.log", echo=self.echo))
        if not self.sitl.wait_ready("rover-sitl ready", 30):
            raise RuntimeError(f"rover-sitl not ready:\n{self.sitl.tail()}")
        return self.sitl

    def start_bridge(self, preset: str = "outliers", rate_hz: float | None = 10.0,
                     extra: tuple[str, ...] = ()) -> Child:
        argv = command("mocap-bridge", "--source", "sitl", "--name", self.name, "--preset", preset,
                       "--seed", str(self.seed), "--zenoh-connect", self.zep, *extra)
        if rate_hz:
            argv += ["--rate", f"{rate_hz:g}"]
        self.bridge = self.kids.add(Child("bridge", argv, self.dir / "bridge.log", echo=self.echo))
        if not self.bridge.wait_ready("mocap-bridge ready", 30):
            raise RuntimeError(f"mocap-bridge not ready:\n{self.bridge.tail()}")
        return self.bridge

    def start_gcs(self, filter: str = "ekf_aqr", controller: str = "stanley", duration_s: float = 20.0,
                  extra: tuple[str, ...] = ()) -> Child:
        argv = command("rover-gcs", "run", "--master", self.gcs_conn, "--zenoh-connect", self.zep,
                       "--zenoh-listen", f"tcp/127.0.0.1:{self.gcs_zport}", "--name", self.name,
                       "--path", self.path, "--filter", filter, "--controller", controller,
                       "--duration", f"{duration_s:g}", "--speedup", f"{self.speedup:g}",
                       "--run-dir", str(self.gcs_dir), "--json", str(self.gcs_json), "--profile", "sitl",
                       "--no-plots", *extra)
        self.gcs = self.kids.add(Child("gcs", argv, self.dir / "gcs.log", echo=self.echo))
        return self.gcs

    def wait_gcs(self, timeout_s: float) -> int | None:
        deadline = time.monotonic() + timeout_s
        while self.gcs.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.gcs.alive():
            self.gcs.signal(signal.SIGINT)
            try:
                self.gcs.p.wait(15)
            except Exception:
                pass
        return self.gcs.stop(5)

    def wait_gcs_line(self, pattern: str, timeout_s: float) -> bool:
        return self.gcs.wait_ready(pattern, timeout_s)

    def gcs_summary(self) -> dict:
        return json.loads(self.gcs_json.read_text())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.kids.stop_all()


def frame_stall_s(run_csv: str | Path, speedup: float) -> float:
    """Largest delay (vehicle seconds) by which mocap frames reached the GCS loop later than
    their stamps' spacing while driving: a machine too loaded to run at this speedup stalls
    the bridge or the GCS, and the rover drives that long on a stale command."""
    import numpy as np

    from .runlog import read_run_log

    d = read_run_log(run_csv)
    act = np.asarray(d["action"]).astype(str)
    m = np.isin(act, ["drive", "hold"])
    if m.sum() < 3:
        return 0.0
    w, t = d["wall_s"][m], d["t"][m]
    excess = np.diff(w) * speedup - np.diff(t)
    return float(max(excess.max(), 0.0))
