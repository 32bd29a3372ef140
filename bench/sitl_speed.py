"""Benchmark of the Hover SITL: real-time factor at --speed max and the PARAM_SET round trip.

``python -m bench.sitl_speed [--repeat 3] [--out bench/results/sitl.json]``

- real-time factor (vehicle s per wall s) headless with no log, with the MCAP
  log, and with ATTITUDE + 3x PID_TUNING streamed at 100 Hz (vehicle time):
  as the SITL measures it (the peer does not read) and as a pymavlink client
  that drains the stream sees it (both processes share the 2 cores); medians
  over ``--repeat`` runs;
- PARAM_SET -> PARAM_VALUE round trip over UDP on loopback, at --speed 1 and
  --speed max: median and 90th percentile over 200 sets;
- replies through a telemetry flood (``--flood-only`` runs just this): the
  assistant's ``Link`` to a --speed max SITL streaming ATTITUDE, ATTITUDE_TARGET
  and 3x PID_TUNING at 100 Hz vehicle time, with a listener costing 0.5 ms per
  PID_TUNING (a reader on a loaded machine): PARAM_REQUEST_READ -> PARAM_VALUE
  latency (median, p90, max, lost after 5 s) with the backlog shedding on and off.

The machine is shared (2 cores): read medians and ratios, not single runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from sitl.process import SitlProcess

mavlink = mavutil.mavlink
ROOT = Path(__file__).resolve().parents[1]


def _summary(sim) -> dict:
    line = [x for x in sim.stderr_text.splitlines() if x.startswith('{"event": "stopped"')][-1]
    return json.loads(line)


def _connect(port, timeout=10.0):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2) is not None:
            return conn
    raise TimeoutError("no HEARTBEAT from the SITL")


def _ask_100hz_streams(conn) -> None:
    for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_PID_TUNING):
        conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 10000, 0, 0, 0, 0, 0)


def _rtf_at_exit(sim, timeout: float = 120.0) -> float:
    """Wait (at most ``timeout`` wall s) for the SITL to end its ``--duration``, stop it, return its RTF."""
    deadline = time.monotonic() + timeout
    while sim.proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    sim.stop()
    return _summary(sim)["real_time_factor"]


def rtf_headless(duration: float, log: bool) -> float:
    """RTF of a run of ``duration`` vehicle s with nobody connected, as the SITL measures it."""
    with tempfile.TemporaryDirectory() as tmp:
        args = ["--speed", "max", "--duration", str(duration)] + (["--log-dir", tmp] if log else ["--no-log"])
        with SitlProcess(args) as sim:
            return _rtf_at_exit(sim)


def rtf_streaming(wall_window: float = 2.0) -> dict:
    """RTF while ATTITUDE and PID_TUNING stream at 100 Hz to a client, from the received time stamps."""
    with SitlProcess(["--speed", "max", "--no-log"]) as sim:
        conn = _connect(sim.port)
        _ask_100hz_streams(conn)
        first = None
        last = None
        received = 0
        t_end = None
        deadline = time.monotonic() + wall_window + 10
        while time.monotonic() < deadline:
            m = conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.5)
            if m is None:
                continue
            now = time.monotonic()
            if first is None:
                first = (now, m.time_boot_ms)
                t_end = now + wall_window
            last = (now, m.time_boot_ms)
            received += 1
            if now >= t_end:
                break
        sim.stop()
    wall = last[0] - first[0]
    vehicle = (last[1] - first[1]) / 1000.0
    return {"rtf": vehicle / wall, "attitude_received_per_vehicle_s": received / vehicle if vehicle else 0.0}


def rtf_streaming_sitl_side(duration: float = 300.0) -> float:
    """The SITL's own RTF streaming ATTITUDE + PID_TUNING at 100 Hz to a peer that does not read.

    The kernel drops what the peer does not read, so this is the simulator's
    cost of encoding and sending, without a client competing for the CPU.
    """
    with SitlProcess(["--speed", "max", "--no-log", "--duration", str(duration)]) as sim:
        _ask_100hz_streams(_connect(sim.port))
        return _rtf_at_exit(sim)


def param_round_trip(speed: str, n: int = 200) -> dict:
    """PARAM_SET -> matching PARAM_VALUE latency in ms: median and 90th percentile."""
    with SitlProcess(["--speed", speed, "--no-log"]) as sim:
        conn = _connect(sim.port)
        lat = []
        for i in range(n):
            value = 20.0 + (i % 50)
            t0 = time.perf_counter()
            conn.mav.param_set_send(1, 1, b"HOV_RLL_KP", value, mavlink.MAV_PARAM_TYPE_REAL32)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
                if m is not None and m.param_id == "HOV_RLL_KP" and m.param_value == value:
                    lat.append((time.perf_counter() - t0) * 1000)
                    break
        sim.stop()
    lat.sort()
    return {"median_ms": statistics.median(lat), "p90_ms": lat[int(0.9 * (len(lat) - 1))], "answered": len(lat), "sent": n}


def reply_latency_under_flood(shed: bool, n: int = 30, listener_cost_s: float = 0.0005) -> dict:
    """PARAM_VALUE latency (ms) through the assistant's Link while telemetry floods it (see module doc)."""
    from assistant.link import Link  # noqa: PLC0415 - the bench measures the assistant's reader too

    with SitlProcess(["--speed", "max", "--no-log"]) as sim:
        link = Link(f"udpout:127.0.0.1:{sim.port}", lost_after=30).open()
        try:
            link.wait_vehicle(10.0)
            link.shed_backlog = shed
            link.add_listener(lambda msg: time.sleep(listener_cost_s) if msg.get_type() == "PID_TUNING" else None)
            m = link.mavlink
            for msg_id in (m.MAVLINK_MSG_ID_ATTITUDE, m.MAVLINK_MSG_ID_PID_TUNING, m.MAVLINK_MSG_ID_ATTITUDE_TARGET):
                link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 10_000], timeout=2.0)
            time.sleep(2.0)  # let the backlog build
            lat, lost = [], 0
            for _ in range(n):
                with link.subscribe("PARAM_VALUE", lambda v: v.param_id == "HOV_RLL_KP") as sub:
                    t0 = time.perf_counter()
                    link.send(link.encoder.param_request_read_encode(1, 1, b"HOV_RLL_KP", -1))
                    try:
                        sub.get(5.0)
                        lat.append((time.perf_counter() - t0) * 1000)
                    except TimeoutError:
                        lost += 1
            stats = dict(link.stats)
        finally:
            link.close()
    lat.sort()
    return {"shed": shed, "median_ms": statistics.median(lat) if lat else None,
            "p90_ms": lat[int(0.9 * (len(lat) - 1))] if lat else None, "max_ms": lat[-1] if lat else None,
            "answered": len(lat), "lost_after_5s": lost, "telemetry_shed": stats["telemetry_shed"],
            "backlogs": stats["backlogs"], "messages_parsed": stats["received"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flood-only", action="store_true", help="only the replies-through-a-flood measurement")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--duration", type=float, default=60.0, help="vehicle seconds per headless run (default 60)")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "sitl.json"))
    args = p.parse_args(argv)
    r = args.repeat
    flood = {("on" if shed else "off"): reply_latency_under_flood(shed) for shed in (True, False)}
    for label, f in flood.items():
        print(f"replies through a flood, shedding {label}: median {f['median_ms']} ms, p90 {f['p90_ms']} ms, "
              f"max {f['max_ms']} ms, {f['answered']} answered, {f['lost_after_5s']} lost after 5 s; "
              f"{f['telemetry_shed']} telemetry frames shed in {f['backlogs']} backlogs, {f['messages_parsed']} parsed")
    if args.flood_only:
        out = Path(args.out).with_name("sitl_flood.json")
        out.write_text(json.dumps(flood, indent=2) + "\n")
        print(f"wrote {out}", file=sys.stderr)
        return 0
    results = {"reply_under_flood": flood,
        "rtf_headless_no_log": statistics.median(rtf_headless(args.duration, False) for _ in range(r)),
        "rtf_headless_mcap_log": statistics.median(rtf_headless(args.duration, True) for _ in range(r)),
    }
    results["rtf_streaming_100hz_sitl_side"] = statistics.median(rtf_streaming_sitl_side() for _ in range(r))
    streams = [rtf_streaming() for _ in range(r)]
    results["rtf_streaming_100hz_draining_client"] = statistics.median(s["rtf"] for s in streams)
    results["streaming_attitude_received_per_vehicle_s"] = statistics.median(s["attitude_received_per_vehicle_s"] for s in streams)
    for speed in ("1", "max"):
        rt = param_round_trip(speed)
        results[f"param_set_rtt_speed_{speed}_median_ms"] = rt["median_ms"]
        results[f"param_set_rtt_speed_{speed}_p90_ms"] = rt["p90_ms"]
        results[f"param_set_answered_speed_{speed}"] = f"{rt['answered']}/{rt['sent']}"
    results["repeat"] = r
    width = max(len(k) for k in results)
    for k, v in results.items():
        if k != "reply_under_flood":
            print(f"{k:<{width}}  {v:.3f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
