"""One PX4 SIH test flight, downloaded and identified: what tests/test_px4_flight.py and bench/px4_flight.py share."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


from assistant.link import Link
from assistant.params import ParamClient
from assistant.vehicles.px4.flight import Px4Flight, Px4FlightError, Px4Plan, Px4Record, Px4Test
from assistant.vehicles.px4.ident import RateFit, expected_fit, fit_rate, torque_step_equivalent
from assistant.vehicles.px4.peer import Px4NotFound, Px4Peer, find_px4
from assistant.vehicles.px4.ulog import LogDownload, download_records
from testkit.peers import find_peer, requires
from testkit.zygote import run as cli_run


PEER, PEER_MISSING = find_peer(find_px4, Px4NotFound)  # the firmware, or why it is not found
requires_px4 = requires(PEER, PEER_MISSING)


@dataclass
class FlightRun:
    """What one flight gave: phase times (vehicle s), wall times (s), the records, the fits."""

    speed: float
    instance: int
    tests: dict[str, Px4Test]
    phases: list[tuple[str, float]]
    airborne_s: float
    flight_wall_s: float
    hover_thrust: float
    download: LogDownload | None
    armed_read: dict[str, Any]
    records: dict[str, Px4Record] = field(default_factory=dict)
    fits: dict[str, RateFit] = field(default_factory=dict)
    expected: dict[str, dict[str, float]] = field(default_factory=dict)
    d_eq: dict[str, float] = field(default_factory=dict)  # torque step, torque set-point units
    ct_original: dict[str, float] = field(default_factory=dict)
    ct_after: dict[str, float] = field(default_factory=dict)
    armed_after: bool = True
    problems: list[str] = field(default_factory=list)
    error: Px4FlightError | None = None  # the flight's abort, if any (then no download)


def fly(tmp: Path, axes: tuple[str, ...] = ("roll",), *, speed: float = 5.0, plan: Px4Plan | None = None,
        altitude_m: float = 5.0) -> FlightRun:
    """Start PX4 SIH at ``speed``, fly the tests of ``axes``, download the ULog and fit each axis's rate plant.

    While airborne (in Hold, before OFFBOARD: no set-points to stream) the log being written is
    listed and its first 64 kB read over LOG_REQUEST, to measure whether and how fast that works mid-flight.
    """
    plan = plan or Px4Plan()
    # lost_after 10 heartbeat periods: on a loaded machine the reader of a log download can lag seconds behind
    # the datagrams (measured: a 3.1 s silence at a load average of 15), heartbeats queued behind LOG_DATA
    with Px4Peer(speed, run_dir=tmp / "px4") as peer, Link(peer.connect_url, lost_after=10.0) as link:
        link.wait_vehicle(15.0)
        client = ParamClient(link, timeout=1.0, retries=6)
        flight = Px4Flight(link, speed_floor=max(0.3, speed / 10.0), params=client)
        armed_read: dict[str, Any] = {}

        def probe(text: str) -> None:
            if text == "offboard" and not armed_read:
                from assistant.log_download import LogClient

                lc = LogClient(link)
                w = time.monotonic()
                entries = lc.list_logs()
                data, stats = lc.read(entries[-1].id, 0, 64 * 1024, timeout=30.0)
                lc.end_transfer()
                armed_read.update(size=entries[-1].size, bytes=len(data), wall_s=time.monotonic() - w,
                                  ulog_magic=data[:7] == b"ULog\x01\x12\x35")

        flight._on_phase = probe
        w0 = time.monotonic()
        error: Px4FlightError | None = None
        tests: dict[str, Px4Test] = {}
        try:
            tests = flight.fly(axes, plan, altitude_m=altitude_m)
        except Px4FlightError as exc:  # the abort under test: the vehicle is read back below
            error = exc
        wall = time.monotonic() - w0
        ct_after = client.get_many(sorted(flight.ct_original))
        armed = link.wait("HEARTBEAT", timeout=5.0).base_mode & 128
        dl, records = download_records(link, tmp / "flight.ulg", tests, sleep=flight.sleep) if error is None else (None, {})
        run = FlightRun(speed=speed, instance=peer.instance, tests=tests, phases=list(flight.phases),
                        airborne_s=flight.flight_s, flight_wall_s=wall, hover_thrust=flight.hover_thrust, download=dl,
                        armed_read=armed_read, ct_original=dict(flight.ct_original), ct_after=ct_after,
                        armed_after=bool(armed), problems=list(flight.problems), error=error)
    if dl is None:
        return run
    run.records = records
    for axis, rec in run.records.items():
        run.fits[axis] = fit_rate(rec)
        run.expected[axis] = expected_fit(rec)
        if rec.t_dist is not None:
            run.d_eq[axis] = torque_step_equivalent(rec, run.fits[axis])
    return run


API_PORT_BASE = 14540  # where PX4 instance N's API/offboard link sends (the peer README's port table)


def set_datalink_failsafe(peer: Px4Peer, value: int = 3, timeout: float = 60.0) -> None:
    """``mavtune params set NAV_DLL_ACT=value`` (3 Land), as a user runs it before a tune, over the API link.

    The peer boots with ``NAV_DLL_ACT`` 0, which ``mavtune tune`` refuses to fly; its GCS link answers
    only its first sender, which must be the tune, so the write goes over the API link
    (``udpin:127.0.0.1:14540+N``). AssertionError if the command fails.
    """
    import json

    root = Path(__file__).resolve().parents[1]
    proc = cli_run(["params", "set", f"NAV_DLL_ACT={value}", "--connect",
                           f"udpin:127.0.0.1:{API_PORT_BASE + peer.instance}", "--json"], timeout=timeout, cwd=str(root))
    assert proc.returncode == 0, proc.stderr[-1000:]
    assert json.loads(proc.stdout)["params"]["NAV_DLL_ACT"] == value, proc.stdout
