"""The assistant's MAVLink layer against the real SITL process over UDP on loopback.

No mocked MAVLink: every test starts ``python -m sitl`` on a free port
(``udpin:127.0.0.1:0``) and talks to it with :class:`assistant.link.Link`.
"""

from __future__ import annotations

import math
import secrets
import signal
import time

import numpy as np
import pytest

from assistant.link import Link, LinkLostError, LinkTimeoutError
from assistant.params import (
    GainSets,
    ParamClient,
    ParamError,
    ParamMismatchError,
    read_backup,
)
from assistant.vehicles.hover import HoverProfile
from contract import AXES, hover_param_names, hover_spec
from assistant.recorder import McapRecorder
from assistant.vehicles.hover.steptest import EnvelopeExceededError, StepTester, TestPlan, set_telemetry_rates
from assistant.telemetry import Telemetry
from sitl.process import SitlProcess

pytestmark = pytest.mark.timeout(90)

# SITL defaults (sitl/param_table.py): what a fresh vehicle must report.
DEFAULT_RLL = {"KP": 30.0, "TI": 4.0, "TD": 0.8, "BETA": 1.0, "GAMMA": 0.0, "N": 0.05, "ALPHA": 0.0, "TAU": 0.0}


@pytest.fixture
def sim():
    with SitlProcess(["--speed", "10", "--no-log"]) as s:
        yield s


@pytest.fixture
def link(sim):
    with Link(f"udpout:127.0.0.1:{sim.port}") as lk:
        lk.wait_vehicle(5.0)
        yield lk


def test_link_finds_the_vehicle_and_filters_its_messages(link):
    assert (link.target_system, link.target_component) == (1, 1)
    hb = link.wait("HEARTBEAT", timeout=3.0)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert link.stats["from_vehicle"] > 0 and not link.lost


def test_wait_times_out_on_a_message_never_sent(link):
    t0 = time.monotonic()
    with pytest.raises(LinkTimeoutError):
        link.wait("GPS_RAW_INT", timeout=0.3)
    assert 0.25 < time.monotonic() - t0 < 2.0  # bounded by its deadline (+ scheduling slack)


def test_link_lost_when_the_vehicle_dies(sim):
    with Link(f"udpout:127.0.0.1:{sim.port}", heartbeat_period=1.0, lost_after=2.0) as lk:
        lk.wait_vehicle(5.0)
        sim.proc.send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(LinkLostError, match="no heartbeat"):
            lk.wait("HEARTBEAT", lambda m: False, timeout=10.0)  # a waiter is woken by the loss
        # lost after 2 heartbeat periods (2 s) without one; the SITL at speed 10 beats every 0.1 s wall
        assert 1.5 < time.monotonic() - t0 < 4.0
        assert lk.lost


def test_no_vehicle_gives_a_timeout_not_a_hang():
    with SitlProcess(["--speed", "10", "--no-log"]) as s:
        port = s.port
    with Link(f"udpout:127.0.0.1:{port}") as lk:  # the SITL is gone: nobody answers
        with pytest.raises(LinkTimeoutError, match="no heartbeat"):
            lk.wait_vehicle(1.0)


def test_params_get_set_verified_and_refusal_names_the_parameter(link):
    client = ParamClient(link)
    assert client.get("HOV_RLL_KP") == 30.0
    assert client.set("HOV_RLL_KP", 42.5) == 42.5
    assert client.get("HOV_RLL_KP") == 42.5
    with pytest.raises(ParamMismatchError, match="HOV_RLL_KP"):
        client.set("HOV_RLL_KP", 2500.0)  # bound 2000: the vehicle keeps 42.5
    assert client.get("HOV_RLL_KP") == 42.5
    with pytest.raises(ParamError, match="finite"):
        client.set("HOV_RLL_KP", math.nan)
    with pytest.raises(TimeoutError, match="HOV_NOPE"):
        ParamClient(link, timeout=0.2, retries=2).get("HOV_NOPE")


def test_param_list_has_every_gain(link):
    values = ParamClient(link).list(timeout=5.0)
    assert set(hover_param_names(AXES)) <= set(values)
    # float32 storage: relative 1e-7 (float32 epsilon 6e-8)
    assert {k[len("HOV_RLL_"):]: v for k, v in values.items() if k.startswith("HOV_RLL_")} == pytest.approx(DEFAULT_RLL, rel=1e-7)


def test_backup_restores_every_parameter(link, tmp_path):
    client = ParamClient(link)
    sets = GainSets(client, AXES, tmp_path / "backup.json", profile=HoverProfile())
    original = sets.snapshot()
    assert read_backup(tmp_path / "backup.json") == original  # written before any change
    # change every parameter to another in-bounds value
    changed = {}
    for name, value in original.items():
        lo, hi = hover_spec(name).lower, hover_spec(name).upper
        changed[name] = value * 0.5 + 0.01 if value * 0.5 + 0.01 <= hi and value > lo else min(hi, lo + 0.25)
        assert changed[name] != value
    client.set_many(changed)
    assert client.get_many(original) == pytest.approx(changed, rel=1e-6)  # float32 storage
    sets.restore()
    assert client.get_many(original) == original  # exact: the backup holds the float32 values read


def test_command_ack_is_matched_by_what_it_answers(link):
    """The SITL echoes the disturbance axis in result_param2 (docs/interfaces.md): an ACK
    for roll must not pass for a pitch command's answer (the late-ACK case of a lossy link)."""
    roll = 1
    assert link.command_long(31010, [roll, 0.0, 0.0], timeout=0.3, retries=2,
                             answers=lambda a: a.result_param2 == roll) == 0
    t0 = time.monotonic()
    with pytest.raises(LinkTimeoutError, match="31010 after 2 tries"):
        link.command_long(31010, [roll, 0.0, 0.0], timeout=0.3, retries=2,
                          answers=lambda a: a.result_param2 == 2)
    assert time.monotonic() - t0 >= 0.3 + 0.45 - 0.05  # both waits ran (0.3 s, then 1.5 x 0.3 s)


def test_telemetry_rates_are_confirmed_by_what_arrives(link):
    """An accepted SET_MESSAGE_INTERVAL is not taken on trust: the streams must flow.

    The SITL streams at most once per 0.01 s control step (docs/sitl.md), so 100 Hz is
    confirmed and 400 Hz (samples 10 ms apart against at most 1.5 x 2.5 ms) is not."""
    set_telemetry_rates(link, 100.0)
    with link.subscribe("ATTITUDE") as sub:  # one queue: no sample slips between the two reads
        spacing_ms = [-sub.get(2.0).time_boot_ms + sub.get(2.0).time_boot_ms for _ in range(5)]
    assert min(spacing_ms) == 10, spacing_ms  # lossless loopback: consecutive samples (10 ms, exact ms)
    with pytest.raises(LinkTimeoutError, match="ATTITUDE, ATTITUDE_TARGET not streaming at 400 Hz after 2"):
        set_telemetry_rates(link, 400.0, confirm_s=0.5, rounds=2)


def _setup_test(link, recorder=None):
    tel = Telemetry(link, recorder)
    set_telemetry_rates(link, 100.0)
    tel.wait_first(5.0)
    link.command_long(400, [1.0])  # arm
    return tel, StepTester(link, tel)


def test_step_test_records_vehicle_time_and_stamps_pid_tuning(tmp_path):
    # Real time (--speed 1): a phase ends on a command's round trip, which at speed 10 is ten times
    # its wall time in vehicle seconds (a loaded run: 0.8 s of wall clock became 8 s of hold).
    path = tmp_path / "test.mcap"
    with SitlProcess(["--speed", "1", "--no-log"]) as sim, Link(f"udpout:127.0.0.1:{sim.port}") as link, \
            McapRecorder(path) as rec:
        link.wait_vehicle(5.0)
        tel, tester = _setup_test(link, rec)
        plan = TestPlan(hold=2.0, disturb=2.0, back=0.5, settle=0.3)
        records = tester.run(["roll", "pitch"], plan)
        tel.close()
    for axis in ("roll", "pitch"):
        r = records[axis]
        dt = np.diff(r.t)
        # 100 Hz in vehicle time, each PID_TUNING on its ATTITUDE's 10 ms grid: dt = 0.01 s within 1 ms
        assert np.median(dt) == pytest.approx(0.01, abs=1e-3)
        assert np.all(dt > 0)
        # durations in vehicle time: waits end on the first ATTITUDE past the target, so within 2 samples
        # + the next command's round trip: up to 1 s of wall clock on a loaded machine, still half of
        # a phase (a phase of twice its plan fails)
        two_samples = 0.02 + 1e-9  # 2 x 10 ms, and the float rounding of a difference of sample times
        assert plan.hold - two_samples <= r.t_dist - r.t_step <= plan.hold + 1.0
        assert plan.disturb - two_samples <= r.t_off - r.t_dist <= plan.disturb + 1.0
        assert np.all(r.d[r.t < r.t_dist] == 0.0) and np.all(r.d[(r.t >= r.t_dist) & (r.t < r.t_off)] == -2.0)
        # the set-point in force is the commanded amplitude between step and off
        inside = (r.t >= r.t_step) & (r.t < r.t_off)
        assert np.allclose(r.r[inside], plan.amplitude, atol=1e-6)
        # the angle moved towards the step (5 deg): at least half of it
        assert r.y[inside].max() > 0.5 * plan.amplitude
    # the recorded MCAP reads back through identification with the same samples
    from identification import read_log

    data = read_log(path)
    assert {"roll", "pitch"} <= set(data)
    roll = data["roll"]
    sel = (roll.t >= records["roll"].t[0]) & (roll.t <= records["roll"].t[-1])
    assert sel.sum() == records["roll"].t.size
    assert np.allclose(roll.y[sel], records["roll"].y) and np.allclose(roll.u[sel], records["roll"].u)


def test_envelope_exceeded_aborts_the_test_and_levels_the_vehicle(link):
    tel, tester = _setup_test(link)
    # 5 deg step in a 6 deg envelope with the soft default gains: the overshoot (> 20 %) leaves it
    plan = TestPlan(amplitude=math.radians(5.0), envelope=math.radians(6.0), hold=4.0)
    with pytest.raises(EnvelopeExceededError, match="envelope"):
        tester.run(["roll"], plan)
    assert tester.setpoint["roll"] == 0.0
    pid = link.wait("PID_TUNING", lambda m: m.axis == 1, timeout=2.0)
    assert pid.desired == 0.0  # the vehicle holds level again


def test_signed_link_sets_parameters(tmp_path):
    key = secrets.token_bytes(32)
    (tmp_path / "k").write_text(key.hex())
    with SitlProcess(["--speed", "10", "--no-log", "--signing-key", str(tmp_path / "k")]) as s:
        with Link(f"udpout:127.0.0.1:{s.port}", signing_key=key) as lk:
            lk.wait_vehicle(5.0)
            assert ParamClient(lk).set("HOV_PIT_KP", 33.0) == 33.0
            assert lk.stats["bad_signature"] == 0
        with Link(f"udpout:127.0.0.1:{s.port}", signing_key=secrets.token_bytes(32)) as wrong:
            # frames signed with another key are dropped: the vehicle is never heard
            with pytest.raises(LinkTimeoutError):
                wrong.wait_vehicle(1.0)
            assert wrong.stats["bad_signature"] > 0


def test_link_comes_back_after_the_vehicle_pauses(sim):
    with Link(f"udpout:127.0.0.1:{sim.port}", heartbeat_period=1.0, lost_after=1.5) as lk:
        lk.wait_vehicle(5.0)
        sim.proc.send_signal(signal.SIGSTOP)  # the vehicle freezes: no heartbeat
        try:
            with pytest.raises(LinkLostError):
                lk.wait("HEARTBEAT", lambda m: False, timeout=10.0)
        finally:
            sim.proc.send_signal(signal.SIGCONT)
        lk.wait_alive(5.0)  # heartbeats resume: usable again
        assert lk.recoveries == 1 and not lk.lost
        assert ParamClient(lk).get("HOV_RLL_KP") == 30.0


def test_restore_rides_out_a_pause_and_names_what_it_cannot_restore(sim, tmp_path):
    import threading

    with Link(f"udpout:127.0.0.1:{sim.port}", heartbeat_period=1.0, lost_after=1.5) as lk:
        lk.wait_vehicle(5.0)
        client = ParamClient(lk, timeout=0.3, retries=2)
        sets = GainSets(client, ["roll"], tmp_path / "b.json", profile=HoverProfile())
        sets.snapshot()
        client.set_many({"HOV_RLL_KP": 50.0, "HOV_RLL_TI": 2.0})
        sim.proc.send_signal(signal.SIGSTOP)
        resume = threading.Timer(2.5, sim.proc.send_signal, args=(signal.SIGCONT,))
        resume.start()
        try:
            restored = sets.restore(deadline_s=15.0)  # the first sets time out / meet a lost link
        finally:
            resume.join()
        assert restored.complete and restored.actual["HOV_RLL_KP"] == 30.0  # read back, not assumed
        assert client.get_many(["HOV_RLL_KP", "HOV_RLL_TI"]) == {"HOV_RLL_KP": 30.0, "HOV_RLL_TI": 4.0}

        client.set("HOV_RLL_TD", 0.5)
        sim.proc.send_signal(signal.SIGKILL)  # gone for good
        from assistant.params import RestoreError

        t0 = time.monotonic()
        with pytest.raises(RestoreError, match="HOV_RLL_TD") as info:
            sets.restore(deadline_s=3.0)
        # nothing can be read back from a dead vehicle: every parameter's state is unknown, and named
        assert set(info.value.names) >= {"HOV_RLL_KP", "HOV_RLL_TD", "HOV_RLL_TI"}
        assert all(v is None for v in info.value.report.actual.values())
        assert time.monotonic() - t0 < 6.0  # bounded by the deadline (+ one attempt)
