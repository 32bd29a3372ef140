"""The bad-log corpus, built from first principles at run time (tests and bench/reliability.py).

A valid step log of the paper's hover axis, 0.1/s^2 e^(-0.12 s), then truncated,
corrupted, emptied, mis-typed...; the valid files are the positive controls.
"""

from __future__ import annotations

import io
import json
import math
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# -- the corpus ------------------------------------------------------------

HOVER_B0, HOVER_L, DT = 0.1, 0.12, 0.01  # paper Section VI: 0.1/s^2 e^(-0.12 s), 100 Hz


def hover_step_data(duration_s=30.0, seed=0):
    """A closed-loop step log of the hover axis (double integrator, input delay, PD + small I).

    Semi-implicit Euler at 1 kHz, sampled at 100 Hz; set-point steps of +-0.087 rad
    (5 deg) every 5 s, encoder quantization 0.04 deg as on the rig.
    """
    rng = np.random.default_rng(seed)
    h, sub = 0.001, int(round(DT / 0.001))
    n = int(duration_s / DT)
    delay_steps = int(round(HOVER_L / h))
    buf = [0.0] * delay_steps
    kp, td, ti = 30.0, 0.8, 4.0
    y = v = integ = 0.0
    t_out, u_out, y_out, r_out = [], [], [], []
    q = math.radians(0.04)
    for k in range(n):
        t = k * DT
        r = 0.087 if (int(t // 5.0) % 2) else 0.0
        ym = round(y / q) * q + rng.normal(0, q / 4)
        e = r - ym
        integ += e * DT
        u = float(np.clip(kp * (e + integ / ti - td * v), -10, 10))
        t_out.append(t), u_out.append(u), y_out.append(ym), r_out.append(r)
        for _ in range(sub):
            buf.append(u)
            v += HOVER_B0 * buf.pop(0) * h
            y += v * h
    return np.array(t_out), np.array(u_out), np.array(y_out), np.array(r_out)


def write_csv(path, t, u, y, r=None):
    cols = [t, u, y] + ([r] if r is not None else [])
    header = "t,u,y" + (",r" if r is not None else "")
    with open(path, "w", encoding="utf-8") as f:
        f.write(header + "\n")
        for row in zip(*cols):
            f.write(",".join(f"{v:.6g}" for v in row) + "\n")
    return path


def write_mcap(path, t, u, y, r, *, topic_prefix="", drop_field=None, schema_encoding="jsonschema",
               message_encoding="json", raw_data=None):
    """An MCAP log as docs/interfaces.md section 4 describes (JSON messages, jsonschema schemas)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="mavtune-tests")
        schema = {"type": "object", "properties": {k: {"type": "number"} for k in
                                                   ("t", "desired", "achieved", "u", "P", "I", "D", "FF", "d")}}
        sid = w.register_schema("mavtune.AxisControl", schema_encoding, json.dumps(schema).encode())
        asid = w.register_schema("mavtune.Attitude", schema_encoding, json.dumps({"type": "object"}).encode())
        cid = w.register_channel(f"{topic_prefix}/pid/roll", message_encoding, sid)
        acid = w.register_channel(f"{topic_prefix}/attitude", message_encoding, asid)
        for k in range(len(t)):
            ns = int(round(t[k] * 1e9))
            att = {"t": t[k], "roll": y[k], "pitch": 0.0, "yaw": 0.0, "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}
            msg = {"t": t[k], "desired": r[k], "achieved": y[k], "u": u[k], "P": u[k], "I": 0.0, "D": 0.0, "FF": 0.0, "d": 0.0}
            if drop_field:
                msg.pop(drop_field)
                att.pop("roll" if drop_field == "achieved" else "t", None)
            data = raw_data(k) if raw_data else json.dumps(msg).encode()
            w.add_message(acid, log_time=ns, data=json.dumps(att).encode() if not raw_data else data, publish_time=ns)
            w.add_message(cid, log_time=ns, data=data, publish_time=ns)
        w.finish()
    return path


def write_other_schema_mcap(path):
    """A well-formed MCAP of somebody else: protobuf-encoded camera frames, no attitude at all."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="other")
        sid = w.register_schema("foxglove.CompressedImage", "protobuf", b"\x0a\x05hello")
        cid = w.register_channel("/camera/image", "protobuf", sid)
        rng = random.Random(3)
        for k in range(200):
            w.add_message(cid, log_time=k * 10_000_000, data=rng.randbytes(64), publish_time=k * 10_000_000)
        w.finish()
    return path


def write_tlog(path, *, with_attitude=True, seconds=20.0):
    """A MAVLink telemetry log: 8-byte big-endian us timestamp before each frame (MAVProxy's .tlog)."""
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(io.BytesIO(), srcSystem=1, srcComponent=1)
    t, u, y, r = hover_step_data(seconds)
    with open(path, "wb") as f:
        for k in range(len(t)):
            stamp = int(1.7e15 + t[k] * 1e6).to_bytes(8, "big")
            msgs = []
            if k % 100 == 0:
                msgs.append(m.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
            if with_attitude:
                msgs.append(m.MAVLink_attitude_message(int(t[k] * 1000), y[k], 0.0, 0.0, 0.0, 0.0, 0.0))
                msgs.append(m.MAVLink_pid_tuning_message(1, r[k], y[k], 0.0, u[k], 0.0, 0.0, 0.0, 0.0))
            for msg in msgs:
                f.write(stamp + msg.pack(mav))
    return path


@dataclass(frozen=True)
class BadFile:
    name: str
    path: Path
    what: str
    reader_refuses: bool = True  # False: readable samples, refused later (by the fit)


def build_corpus(directory: Path, *, huge_mb: int = 200) -> tuple[dict[str, Path], list[BadFile]]:
    """Write the positive controls and the bad-file corpus into ``directory``.

    Returns
    -------
    good : dict
        ``{"csv": path, "mcap": path, "tlog": path}``: valid logs (must be read).
    bad : list of BadFile
        Files every reader must refuse with a one-line error.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    rng = random.Random(20261213)
    t, u, y, r = hover_step_data(30.0)
    good = {
        "csv": write_csv(d / "good.csv", t, u, y, r),
        "mcap": write_mcap(d / "good.mcap", t, u, y, r),
        "tlog": write_tlog(d / "good.tlog"),
    }
    bad: list[BadFile] = []

    def add(name, what, content: bytes | None = None, path: Path | None = None, reader_refuses=True):
        p = path or d / name
        if content is not None:
            p.write_bytes(content)
        bad.append(BadFile(name, p, what, reader_refuses))

    csv_text = (d / "good.csv").read_text()
    lines = csv_text.splitlines()
    add("empty.csv", "empty CSV", b"")
    add("header_only.csv", "CSV header and no rows", (lines[0] + "\n").encode())
    add("no_header.csv", "CSV without a header row", ("\n".join(lines[1:]) + "\n").encode())
    add("missing_column.csv", "CSV without the input column",
        ("\n".join(",".join(v for i, v in enumerate(ln.split(",")) if i != 1) for ln in lines) + "\n").encode())
    mid = len(lines) // 2

    def with_row(row):
        return ("\n".join(lines[:mid] + [row] + lines[mid:]) + "\n").encode()

    add("non_numeric.csv", "a row with text in a number column", with_row("15.005,abc,0.01,0"))
    add("nan_rows.csv", "rows of NaN", with_row("15.005,nan,nan,nan"))
    add("inf_rows.csv", "a row of inf", with_row("15.005,inf,-inf,0"))
    add("ragged.csv", "a row with a missing field", with_row("15.005,1.0"))
    add("empty_field.csv", "a row with an empty field", with_row("15.005,,0.01,0"))
    shuffled = lines[1:]
    rng.shuffle(shuffled)
    add("unsorted.csv", "rows out of time order", ("\n".join([lines[0]] + shuffled) + "\n").encode())
    add("duplicate_time.csv", "a time stamp repeated", with_row(lines[mid]))
    add("too_short.csv", "three samples", ("\n".join(lines[:4]) + "\n").encode(), reader_refuses=False)
    add("binary.csv", "random bytes named .csv", rng.randbytes(4096))
    add("constant.csv", "no excitation: constant input and output",
        ("t,u,y\n" + "".join(f"{k * DT:.2f},0,0\n" for k in range(3000))).encode(), reader_refuses=False)
    # Huge: a valid header then a 200 MB hole (NUL bytes, sparse on disk). A reader
    # must refuse it by size or stream it, never load it whole.
    huge = d / "huge_sparse.csv"
    with open(huge, "wb") as f:
        f.write((lines[0] + "\n").encode())
        f.seek(huge_mb * 1024 * 1024)
        f.write(b"\n")
    add("huge_sparse.csv", f"{huge_mb} MB CSV (sparse: NUL bytes)", path=huge)

    mcap_bytes = (d / "good.mcap").read_bytes()
    add("empty.mcap", "empty MCAP", b"")
    add("magic_only.mcap", "MCAP magic and nothing else", mcap_bytes[:8])
    add("truncated_header.mcap", "MCAP cut in its header", mcap_bytes[:20])
    add("truncated_half.mcap", "MCAP cut in the middle", mcap_bytes[: len(mcap_bytes) // 2])
    add("truncated_end.mcap", "MCAP without its footer", mcap_bytes[:-30])
    flipped = bytearray(mcap_bytes)
    for _ in range(64):
        flipped[rng.randrange(64, len(flipped) - 64)] ^= 1 << rng.randrange(8)
    add("corrupted.mcap", "MCAP with 64 flipped bits", bytes(flipped))
    add("random.mcap", "random bytes named .mcap", rng.randbytes(65536))
    add("other_schema.mcap", "MCAP of protobuf camera frames", path=write_other_schema_mcap(d / "other_schema.mcap"))
    add("other_topics.mcap", "MCAP whose topics are not mavtune's",
        path=write_mcap(d / "other_topics.mcap", t, u, y, r, topic_prefix="/robot7"))
    add("missing_field.mcap", "MCAP whose /pid/roll has no u",
        path=write_mcap(d / "missing_field.mcap", t, u, y, r, drop_field="u"))
    add("not_json.mcap", "MCAP with json encoding but non-JSON bytes",
        path=write_mcap(d / "not_json.mcap", t, u, y, r, raw_data=lambda k: b"\xff\x00 not json"))
    add("json_not_object.mcap", "MCAP whose JSON messages are lists",
        path=write_mcap(d / "json_not_object.mcap", t, u, y, r, raw_data=lambda k: b"[1, 2, 3]"))
    add("json_nan.mcap", "MCAP whose messages hold NaN",
        path=write_mcap(d / "json_nan.mcap", t, u, y, r,
                        raw_data=lambda k: json.dumps({"t": k * DT, "desired": 0, "achieved": float("nan"), "u": float("nan"),
                                                       "P": 0, "I": 0, "D": 0, "FF": 0, "d": 0}).encode()))

    tlog_bytes = (d / "good.tlog").read_bytes()
    add("empty.tlog", "empty tlog", b"")
    add("random.tlog", "random bytes named .tlog", rng.randbytes(1 << 20))
    add("no_attitude.tlog", "tlog of heartbeats only", path=write_tlog(d / "no_attitude.tlog", with_attitude=False))
    add("truncated.tlog", "tlog cut to 300 bytes", tlog_bytes[:300], reader_refuses=False)
    add("random.bin", "random bytes named .bin (DataFlash)", rng.randbytes(1 << 16))
    add("unknown.xyz", "unknown extension and content", rng.randbytes(1024))
    add("missing.csv", "a file that does not exist", path=d / "does-not-exist.csv")
    sub = d / "a_directory.mcap"
    sub.mkdir(exist_ok=True)
    add("directory.mcap", "a directory, not a file", path=sub)
    return good, bad



# A subset for `analyze`: it shares identify's reader (whose refusals are all
# checked above and in-process), so one file per format and failure class. Not constant.csv: it is readable,
# and `analyze` reports any readable log (exit 0, each axis saying why it is not identified; tests/test_fleet_analyze.py).
ANALYZE_NAMES = ["empty.csv", "nan_rows.csv", "unsorted.csv", "huge_sparse.csv", "truncated_half.mcap",
                 "other_schema.mcap", "json_not_object.mcap", "random.tlog", "random.bin", "missing.csv", "directory.mcap"]
