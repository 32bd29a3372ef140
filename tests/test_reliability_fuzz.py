"""SITL hardening: random and mutated MAVLink bytes at the simulator over UDP, and hostile values.

The fuzz mixes random datagrams, real frames with bit flips (1..3 bits: the
MAVLink CRC-16/MCRF4XX has Hamming distance 4, so every such frame must be
refused), truncated, spliced and mis-lengthed frames, frames that claim a
signature, and frames with a *correct* CRC but hostile field values (NaN,
infinity, out-of-range parameters, unknown commands, degenerate quaternions,
random payloads for every message id of the dialect). After it the SITL must
still be running, answer ``PARAM_REQUEST_READ`` on the fuzzed socket and on a
fresh one, still be disarmed, and hold every ``HOV_*`` parameter unchanged.

CI sends >= 10^5 bytes; ``bench/reliability.py`` sends >= 10^6 with the same
generator (:func:`run_fuzz`).
"""

from __future__ import annotations

import math
import struct

import pytest

from sitl.process import SitlProcess
from testkit.fuzz import FuzzGenerator, RawGcs, dialect, raw_frame, run_fuzz, snapshot, stopped_summary

# -- tests -----------------------------------------------------------------

pytestmark = pytest.mark.timeout(120)
CI_FUZZ_BYTES = 1_000_000  # issue 7 asks 10^6 (about 0.5 s here); the bench sends 10^7


def test_crc_builder_makes_frames_pymavlink_accepts():
    """raw_frame is a real MAVLink 2 frame (else the random-payload fuzz would test nothing)."""
    m = dialect()
    payload = struct.pack("<fBB16sB", 42.0, 1, 1, b"HOV_RLL_KP".ljust(16, b"\0"), 9)
    parser = m.MAVLink(None)
    msg = parser.parse_char(raw_frame(23, payload))
    assert msg.get_type() == "PARAM_SET" and msg.param_value == 42.0
    # A single flipped bit is caught by the CRC.
    bad = bytearray(raw_frame(23, payload))
    bad[12] ^= 0x10
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    assert [x.get_type() for x in parser.parse_buffer(bytes(bad)) or []] == ["BAD_DATA"]


def test_generator_is_seeded():
    a, b, c = FuzzGenerator(3), FuzzGenerator(3), FuzzGenerator(4)
    da = [a.datagram() for _ in range(50)]
    assert da == [b.datagram() for _ in range(50)]
    assert da != [c.datagram() for _ in range(50)]


@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signing-on"])
def test_fuzz_leaves_the_sitl_answering_and_unchanged(signing, tmp_path):
    """With signing on, the signature checks meet the junk too (the probe's reads are allowed unsigned)."""
    extra = []
    if signing:
        (tmp_path / "key").write_text(bytes(range(32)).hex())
        extra = ["--signing-key", str(tmp_path / "key")]
    with SitlProcess(["--speed", "1", "--no-log", "--seed", "1", *extra]) as sim:
        with RawGcs(sim.port) as gcs:
            before = snapshot(gcs)
            assert None not in before.values(), before
            result = run_fuzz(sim.port, CI_FUZZ_BYTES, seed=2026)
            assert sim.proc.poll() is None, "the SITL died during the fuzz"
            # Read back through a new peer (the fuzzed socket itself: test_fuzzed_socket_recovers).
            with RawGcs(sim.port) as fresh:
                after = snapshot(fresh)
            gcs.drain()
            hb = gcs.heartbeat()
        code = sim.stop()
    summary = stopped_summary(sim)
    assert result["bytes"] >= 10**5
    assert result["barrier_misses"] == 0, result
    assert after == before, {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    assert hb is not None and not (hb.base_mode & 128), "no heartbeat, or the fuzz armed the vehicle"
    assert code == 0, sim.stderr_text[-1000:]
    assert summary["bad_frames"] > 0 and summary["received"] > 0, summary
    if signing:
        # Every hostile-valued frame is unsigned and state-changing: refused before its handler.
        assert summary["refused_unsigned"] > 0, summary


def test_fuzzed_socket_recovers():
    """The socket that sent the junk is served again after a flush (its parser resyncs)."""
    with SitlProcess(["--speed", "1", "--no-log"]) as sim:
        gen = FuzzGenerator(7)
        with RawGcs(sim.port) as gcs:
            for _ in range(200):
                gcs.send_raw(gen.datagram())
            gcs.send_raw(bytes(300))  # zeros: completes any half-read frame, which then fails its CRC
            gcs.drain()
            assert gcs.read_param("HOV_YAW_KP", timeout=1.0, tries=5) is not None
        assert sim.proc.poll() is None


@pytest.mark.parametrize(
    "name, value",
    [
        ("HOV_RLL_KP", float("nan")),
        ("HOV_RLL_KP", float("inf")),
        ("HOV_RLL_KP", float("-inf")),
        ("HOV_RLL_KP", -1.0),
        ("HOV_RLL_KP", 2000.5),
        ("HOV_PIT_TI", 0.0099),  # float32(0.0099) < 0.01
        ("HOV_PIT_TI", 1000.5),
        ("HOV_YAW_TD", -0.001),
        ("HOV_YAW_TD", 10.01),
        ("HOV_RLL_N", 0.0),
        ("HOV_RLL_N", 10.5),
        ("HOV_PIT_BETA", 5.01),
        ("HOV_YAW_GAMMA", -0.01),
        ("HOV_RLL_ALPHA", 5.01),
        ("HOV_PIT_TAU", -1e-3),
        ("HOV_PIT_TAU", 3.4e38),
    ],
)
def test_param_set_refused_echoes_the_old_value(gcs, name, value):
    old = gcs.read_param(name)
    assert old is not None
    echo = gcs.set_param(name, value, tries=3)  # a set is idempotent: retried against a loaded host
    assert echo == old, f"{name}={value!r}: echoed {echo}, stored was {old}"
    assert gcs.read_param(name) == old


FLOAT32_BOUND_BUG = (
    "sitl/param_table.py compares the float32 value from PARAM_SET with the float64 bound: "
    "float32(0.01) = 0.0099999998 < 0.01, so the documented lower bound of TI cannot be set"
)


@pytest.mark.parametrize("name, value", [
    ("HOV_RLL_KP", 2000.0), ("HOV_YAW_N", 0.001), ("HOV_RLL_TD", 0.0), ("HOV_PIT_TAU", 5.0),
    pytest.param("HOV_PIT_TI", 0.01),
])
def test_param_set_at_the_bounds_is_accepted(gcs, name, value):
    """Positive control: the bounds are inclusive (docs/interfaces.md section 3)."""
    old = gcs.read_param(name)
    assert old is not None
    try:
        echo = gcs.set_param(name, value, tries=3)
        # float32 round trip of the bound: exact for these values within 1 ulp.
        assert echo is not None and math.isclose(echo, value, rel_tol=1e-6, abs_tol=1e-9), echo
    finally:
        gcs.set_param(name, old, tries=3)


@pytest.fixture(scope="module")
def gcs():
    """One SITL and one ground-station socket for the parameter tests (the SITL keeps 16 peers)."""
    with SitlProcess(["--speed", "1", "--no-log"]) as sim, RawGcs(sim.port) as station:
        yield station
