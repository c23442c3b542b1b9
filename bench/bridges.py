"""The bridges under load: ``idcmmd run --emulate`` → ``idcmmd igtl`` / ``idcmmd ros2`` → clients.

Four processes on 127.0.0.1, each started exactly as documented: the daemon on
its emulated paper arm (line rate, ~700 tips/s), the OpenIGTLink bridge, the
ROS 2 bridge, and this process, which is every client at once:

* a Zenoh subscriber to the daemon's tips (the baseline: what any subscriber
  gets, stamped on arrival);
* two OpenIGTLink clients that decode every message with pyigtl, and a third
  that connects and never reads (it must cost the others nothing);
* a Zenoh session on the ROS side that takes the PoseStamped samples as an
  rmw_zenoh subscriber would (data key, attachment) and decodes them with rosbags.

Figures: rates (tips at the subscriber, transforms at each OpenIGTLink client,
poses on ROS 2); latency from the tip's ``t_ns`` (the daemon's clock at the
packet's arrival) to arrival at each client, wall clock, beside the plain
subscriber's in the same run; CPU of each bridge over the window (user+system /
wall, % of one core) beside the daemon's and that of ``idcmmd watch``, a plain
subscriber process taking the same tips. The machine is shared: compare within
a run. Prints JSON, then a readable table.

    python bench/bridges.py [--seconds 20] [--rate 60]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from _common import figure_table

ARM = f"bench{os.getpid()}"


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    v = sorted(values)
    return v[min(len(v) - 1, max(0, round(q / 100 * (len(v) - 1))))]


def _idcmmd(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "idcmm.daemon", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


class IgtlClient:
    """Decodes every message with pyigtl; keeps (arrival ns, message) of TRANSFORMs."""

    def __init__(self, port: int, *, read: bool = True) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        if not read:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        self.transforms: list[tuple[int, float]] = []
        self.counting = False
        if read:
            threading.Thread(target=self._run, daemon=True).start()

    def _exactly(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return buf

    def _run(self) -> None:
        from pyigtl.messages import MessageBase

        try:
            while True:
                fields = MessageBase.parse_header(self._exactly(MessageBase.IGTL_HEADER_SIZE))
                body = self._exactly(fields["body_size"])
                now = time.time_ns()
                msg = MessageBase.create_message(fields["message_type"])
                msg.unpack(fields, body)
                if self.counting and fields["message_type"] == "TRANSFORM":
                    self.transforms.append((now, msg.timestamp))
        except (EOFError, OSError):
            pass


def run(seconds: float, rate: float) -> dict:
    import zenoh

    from idcmm.daemon.bridges import rmw_zenoh as rmw
    from idcmm.daemon.bridges.ros2 import POSE
    from idcmm.daemon.config import ZenohSettings, zenoh_config_from

    zport, igtl_port, ros_port = _free_port(), _free_port(), _free_port()
    daemon_ep, ros_ep = f"tcp/127.0.0.1:{zport}", f"tcp/127.0.0.1:{ros_port}"
    daemon = _idcmmd("run", "--emulate", "--arm", ARM, "--listen", daemon_ep)
    igtl = _idcmmd("igtl", "--arm", ARM, "--connect", daemon_ep,
                   "--listen", f"127.0.0.1:{igtl_port}", "--rate", str(rate))  # fmt: skip
    ros2 = _idcmmd("ros2", "--arm", ARM, "--connect", daemon_ep, "--listen", ros_ep,
                   "--namespace", f"b{os.getpid()}")  # fmt: skip
    # the baseline for the bridges' CPU: a plain subscriber to the same tips in its own process
    watch = _idcmmd("watch", "--arm", ARM, "--connect", daemon_ep)
    procs = {"daemon": daemon, "igtl": igtl, "ros2": ros2, "watch": watch}
    tips: list[int] = []
    poses: list[int] = []
    counting = threading.Event()

    def on_tip(s) -> None:
        if counting.is_set():
            now = time.time_ns()
            tips.append(now - json.loads(s.payload.to_bytes())["t_ns"])

    ts = rmw.typestore()

    def on_pose(s) -> None:
        if counting.is_set():
            now = time.time_ns()
            m = ts.deserialize_cdr(s.payload.to_bytes(), POSE)
            poses.append(now - (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec))

    conf = zenoh_config_from(ZenohSettings(mode="peer", listen=[], connect=[daemon_ep, ros_ep]))
    session = zenoh.open(conf)
    try:
        session.declare_subscriber(f"idcmm/{ARM}/tip", on_tip)
        key = rmw.data_keyexpr(0, f"/b{os.getpid()}/stylus", POSE)
        session.declare_subscriber(key, on_pose)
        deadline = time.monotonic() + 60
        while True:
            try:
                clients = [IgtlClient(igtl_port), IgtlClient(igtl_port)]
                stalled = IgtlClient(igtl_port, read=False)
                break
            except ConnectionRefusedError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        time.sleep(5.0)  # daemon signed on, bridges subscribed, streams steady
        cpu0 = {n: _cpu_seconds(p.pid) for n, p in procs.items()}
        for c in clients:
            c.counting = True
        counting.set()
        t0 = time.monotonic()
        time.sleep(seconds)
        counting.clear()
        for c in clients:
            c.counting = False
        wall = time.monotonic() - t0
        cpu = {n: 100 * (_cpu_seconds(p.pid) - cpu0[n]) / wall for n, p in procs.items()}
        stalled.sock.close()
    finally:
        session.close()
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            p.wait(10)
    igtl_lat = [(now - round(stamp * 1e9)) / 1e6 for c in clients for now, stamp in c.transforms]
    tip_lat = [ns / 1e6 for ns in tips]
    pose_lat = [ns / 1e6 for ns in poses]

    def lat(values: list[float]) -> dict:
        return {k: round(_pct(values, q), 3) for k, q in (("p50", 50), ("p99", 99), ("max", 100))}

    return {
        "seconds": round(wall, 2),
        "rate_hz_asked": rate,
        "tips_hz_at_subscriber": round(len(tips) / wall, 1),
        "transforms_hz_per_client": [round(len(c.transforms) / wall, 1) for c in clients],
        "poses_hz_on_ros2": round(len(poses) / wall, 1),
        "latency_ms_tip_to_subscriber": lat(tip_lat),
        "latency_ms_tip_to_igtl_client": lat(igtl_lat),
        "latency_ms_tip_to_ros2_subscriber": lat(pose_lat),
        "cpu_percent_of_one_core": {n: round(v, 1) for n, v in cpu.items()},
        "exit_codes": {n: p.returncode for n, p in procs.items()},
        "machine": "shared, 2 cores",
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window (s)")
    ap.add_argument("--rate", type=float, default=60.0, help="OpenIGTLink transform rate (Hz)")
    a = ap.parse_args()
    out = run(a.seconds, a.rate)
    print(json.dumps(out, indent=2))

    def ms(d: dict) -> str:
        return f"{d['p50']} / {d['p99']} / {d['max']}"

    cpu = out["cpu_percent_of_one_core"]
    rows = [
        ("tips at a plain subscriber (Hz)", f"{out['tips_hz_at_subscriber']}", "line rate"),
        ("TRANSFORM per client (Hz)",
         " and ".join(map(str, out["transforms_hz_per_client"])), f"{a.rate:g}"),
        ("PoseStamped on ROS 2 (Hz)", f"{out['poses_hz_on_ros2']}", "= tips"),
        ("latency tip → subscriber p50/p99/max (ms)",
         ms(out["latency_ms_tip_to_subscriber"]), "baseline"),
        ("latency tip → OpenIGTLink p50/p99/max (ms)",
         ms(out["latency_ms_tip_to_igtl_client"]), f"≤ baseline + 1/rate ({1000 / a.rate:.1f})"),
        ("latency tip → ROS 2 p50/p99/max (ms)",
         ms(out["latency_ms_tip_to_ros2_subscriber"]), "≈ baseline"),
        ("CPU daemon / igtl / ros2 / watch (% core)",
         f"{cpu['daemon']} / {cpu['igtl']} / {cpu['ros2']} / {cpu['watch']}",
         "bridges ≤ daemon; watch = a plain subscriber"),
    ]  # fmt: skip
    print(figure_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
