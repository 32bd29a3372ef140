"""What any readable log says about a vehicle, identified or not: tracking, rate spectra, gains in force, margins.

``mavtune analyze`` (and each task of ``mavtune fleet``) adds this to its per-axis analysis so that an
ordinary flight without step tests still gives a report: tracking error per axis, the noise and
vibration spectrum of the body rate (``scipy.signal.welch``), the gains the log records, their margins
on the identified model when there is one (python-control through ``tuning.loop_margins``; ArduCopter's
cascade from the ``ATC_*`` analysis), and for an axis that could not be identified, why, and which test
to fly.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["flight_summary", "gains_in_force", "rate_spectrum", "tracking_error", "test_to_fly", "LOG_KINDS"]

#: ``sniff_format`` kind -> what wrote it (the vehicle family the test advice is for).
LOG_KINDS = {"mcap": "mavtune hover SITL (MCAP)", "bin": "ArduPilot DataFlash", "ulog": "PX4 ULog",
             "tlog": "MAVLink telemetry", "csv": "CSV"}

_SPECTRUM_POINTS = 129  # frequency bins kept for the report (welch's nperseg 256)
_NOISE_BAND_HZ = 10.0  # above this, rate content is noise/vibration rather than flying (multirotor rate loops cross at 2-10 Hz)


def _in_segments(steps: Any) -> np.ndarray:
    """Mask of the samples inside the reader's flight segments (all samples when it gave none)."""
    if not steps.segments:
        return np.ones(steps.t.size, dtype=bool)
    mask = np.zeros(steps.t.size, dtype=bool)
    for t0, t1 in steps.segments:
        mask |= (steps.t >= t0) & (steps.t <= t1)
    return mask if mask.sum() >= 2 else np.ones(steps.t.size, dtype=bool)


def tracking_error(steps: Any) -> dict[str, Any] | None:
    """Set-point tracking error ``r - y`` in flight: RMS, max |e|, mean (the unit of ``y``); ``None`` without ``r``."""
    if steps.r is None:
        return None
    sel = _in_segments(steps)
    e = steps.r[sel] - steps.y[sel]
    return {"rms": float(np.sqrt(np.mean(e**2))), "max_abs": float(np.max(np.abs(e))), "mean": float(np.mean(e)),
            "unit": steps.y_unit, "duration_s": float(steps.t[sel][-1] - steps.t[sel][0]), "samples": int(sel.sum())}


def rate_spectrum(steps: Any) -> dict[str, Any] | None:
    """Welch power spectral density of the body rate in flight (rad/s)²/Hz.

    The rate is ``y`` for a rate-loop log and the derivative of the angle otherwise (``np.gradient``).
    Returns the frequencies and PSD (``_SPECTRUM_POINTS`` bins), the total RMS, the RMS above
    ``_NOISE_BAND_HZ`` and the frequency of the largest peak above 1 Hz; ``None`` with under 64 samples.
    """
    from scipy.signal import welch

    sel = _in_segments(steps)
    t, y = steps.t[sel], steps.y[sel]
    if t.size < 64:
        return None
    dt = float(np.median(np.diff(t)))
    # Uniform resampling: logs drop and repeat samples; welch assumes one rate.
    grid = np.arange(t[0], t[-1], dt)
    yg = np.interp(grid, t, y)
    rate = yg if steps.loop == "rate" else np.gradient(yg, dt)
    fs = 1.0 / dt
    f, pxx = welch(rate, fs=fs, nperseg=min(256, rate.size), detrend="linear")
    df = float(f[1] - f[0]) if f.size > 1 else 0.0
    hi = f >= _NOISE_BAND_HZ
    above_1 = f >= 1.0
    peak = float(f[above_1][np.argmax(pxx[above_1])]) if above_1.any() else None
    keep = np.unique(np.linspace(0, f.size - 1, min(_SPECTRUM_POINTS, f.size)).astype(int))
    return {"source": "y" if steps.loop == "rate" else "d(angle)/dt", "fs_hz": fs, "f_hz": f[keep].tolist(),
            "psd": pxx[keep].tolist(), "rms": float(np.sqrt(np.sum(pxx) * df)),
            "rms_above_hz": _NOISE_BAND_HZ, "rms_above": float(np.sqrt(np.sum(pxx[hi]) * df)) if hi.any() else None,
            "peak_hz": peak, "unit": "(rad/s)^2/Hz"}


_TESTS = {
    "mcap": ("a set-point step of about 5 deg held 4 s, then a -2 V disturbance step held 3 s (what `mavtune tune` flies: "
             "`mavtune tune --connect ... --dry-run` records one without changing a gain)"),
    "bin": ("in GUIDED (or ALT_HOLD with a pilot), a 10 deg attitude step held 1.5 s and back (yaw: a 30 deg/s rate step) "
            "with ATTITUDE_FAST logging (LOG_BITMASK bit 0) so that RATE is logged at the loop rate; `mavtune tune "
            "--no-fly` commands these steps"),
    "ulog": ("in Stabilized or Offboard, a quick 10 deg attitude step and back per axis (or PX4's system-identification "
             "excitation), logged with the high-rate profile (SDLOG_PROFILE bit 1) so that the rate loop is sampled at 100 Hz or more"),
    "tlog": ("a 5-10 deg attitude step and back per axis with PID_TUNING streamed at 50 Hz (GCS_PID_MASK on ArduPilot) "
             "and ATTITUDE at 50 Hz"),
    "csv": "a set-point step with the effort and the angle logged at 100 Hz or more",
}


#: A known vehicle's on-board log: where its rate loop is sampled fast enough to identify.
_ONBOARD_KIND = {"arducopter": "bin", "px4": "ulog"}


def _advice_kind(kind: str, vehicle: str | None) -> str:
    """The log to fly for: a known vehicle's telemetry (too slow for its rate loop) points at its on-board log."""
    return _ONBOARD_KIND.get(vehicle or "", kind) if kind == "tlog" else kind


def test_to_fly(kind: str, axis: str, reason: str | None) -> dict[str, str]:
    """Which test identifies ``axis`` of a ``kind`` log (``sniff_format``'s name), and why this log could not."""
    return {"test": _TESTS.get(kind, _TESTS["csv"]).replace("per axis", f"on {axis}"),
            "why_not_identified": reason or "identified"}


# --- gains in force --------------------------------------------------------------------------------------
def _mcap_params(path: Path) -> dict[str, float]:
    """Accepted ``/params`` sets of our MCAP log (the last value of each name); the log records changes only."""
    import json

    from mcap.reader import make_reader

    out: dict[str, float] = {}
    with open(path, "rb") as fh:
        for _schema, _channel, message in make_reader(fh).iter_messages(topics=["/params"]):
            msg = json.loads(message.data)
            if msg.get("accepted") and isinstance(msg.get("value"), (int, float)):
                out[str(msg["name"])] = float(msg["value"])
    return out


@lru_cache(maxsize=4)
def _dataflash_params_cached(path: str, _stamp: tuple) -> dict[str, float]:
    from pymavlink import DFReader

    out: dict[str, float] = {}
    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    try:
        while (msg := log.recv_match(type=["PARM"])) is not None:
            out[str(msg.Name)] = float(msg.Value)
    finally:
        log.close()
    return out


def _stamp(path: Path) -> tuple:
    st = path.stat()
    return (st.st_size, st.st_mtime_ns)


def _dataflash_params(path: Path) -> dict[str, float]:
    """``PARM`` values of a DataFlash log (the last of each name); cached per file (a pass over a BIN costs seconds)."""
    return dict(_dataflash_params_cached(str(path), _stamp(Path(path))))


@lru_cache(maxsize=4)
def _ulog_header_cached(path: str, _stamp: tuple) -> tuple[dict[str, float], dict[str, Any]]:
    from pyulog import ULog

    ulog = ULog(path, [], disable_str_exceptions=True)  # no topic: header, info and parameters only
    params = {str(k): float(v) for k, v in ulog.initial_parameters.items()}
    for _t, name, value in ulog.changed_parameters:
        params[str(name)] = float(value)
    return params, {str(k): v for k, v in ulog.msg_info_dict.items()}


def _ulog_header(path: Path) -> tuple[dict[str, float], dict[str, Any]]:
    """Parameters (changes applied) and info of a ULog; cached per file."""
    params, info = _ulog_header_cached(str(path), _stamp(Path(path)))
    return dict(params), dict(info)


def _ulog_params(path: Path) -> dict[str, float]:
    return _ulog_header(path)[0]


_AP_NAMES = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}
_PX4_NAMES = {"roll": "ROLL", "pitch": "PITCH", "yaw": "YAW"}


def gains_in_force(path: str | Path, kind: str) -> tuple[dict[str, dict[str, float]], str]:
    """The rate/attitude gains the log records, per axis, and where they came from.

    MCAP: the accepted ``HOV_<AX>_*`` sets (the on-board log records changes, not the start values);
    DataFlash: ``PARM`` ``ATC_RAT_<AX>_P/I/D/FF/FLTD``, ``ATC_ANG_<AX>_P``; ULog: the parameters
    ``MC_<AX>RATE_P/I/D/K``, ``MC_<AX>_P``. A kind without parameters gives ``{}``.
    """
    path = Path(path)
    out: dict[str, dict[str, float]] = {}
    if kind == "mcap":
        from contract.hover_params import HOVER_AXIS_PREFIX, HOVER_GAINS

        params = _mcap_params(path)
        for axis, ax in HOVER_AXIS_PREFIX.items():
            g = {s.field: params[f"HOV_{ax}_{s.suffix}"] for s in HOVER_GAINS if f"HOV_{ax}_{s.suffix}" in params}
            if g:
                out[axis] = g
        return out, "/params (accepted sets)"
    if kind == "bin":
        params = _dataflash_params(path)
        for axis, ax in _AP_NAMES.items():
            g = {k: params[n] for k, n in (("P", f"ATC_RAT_{ax}_P"), ("I", f"ATC_RAT_{ax}_I"), ("D", f"ATC_RAT_{ax}_D"),
                                           ("FF", f"ATC_RAT_{ax}_FF"), ("FLTD", f"ATC_RAT_{ax}_FLTD"),
                                           ("ANG_P", f"ATC_ANG_{ax}_P")) if n in params}
            if g:
                out[axis] = g
        return out, "PARM"
    if kind == "ulog":
        params = _ulog_params(path)
        for axis, ax in _PX4_NAMES.items():
            g = {k: params[n] for k, n in (("P", f"MC_{ax}RATE_P"), ("I", f"MC_{ax}RATE_I"), ("D", f"MC_{ax}RATE_D"),
                                           ("K", f"MC_{ax}RATE_K"), ("ANG_P", f"MC_{ax}_P")) if n in params}
            if "D_CUTOFF" not in g and "IMU_DGYRO_CUTOFF" in params:
                g["D_CUTOFF"] = params["IMU_DGYRO_CUTOFF"]
            if g:
                out[axis] = g
        return out, "ULog parameters"
    return out, f"not read from a {kind} log"


def _margins_dict(m: Any) -> dict[str, Any]:
    return {"stable": bool(m.stable), "PM_deg": m.pm_deg, "GM": m.gm_upper, "DM_s": m.dm_s, "Ms": m.ms, "wc": m.wc}


def margins_in_force(kind: str, axis: str, model: Mapping[str, Any] | None, gains: Mapping[str, float] | None,
                     arducopter: Mapping[str, Any] | None = None) -> tuple[dict[str, Any] | None, str | None]:
    """Margins of the loop the vehicle flew, with the true delay, when a model is known; else ``(None, why)``.

    ``model`` is the axis's ``model`` JSON (``b0``, ``a0`` for the rate loop, ``L``, ``extra.hold_delay``).
    Hover: ``PID2DOF(gains)`` on ``b0/s² e^{-Ls}``. PX4: the rate PID ``K (P + I/s + D s/(τ s + 1))``,
    ``τ = 1/(2π IMU_DGYRO_CUTOFF)``, on ``b0/(s + a0) e^{-Ls}``. ArduCopter: the ``ATC_*`` cascade's
    margins from its analysis (``margins_current``).
    """
    if kind == "bin" and arducopter and isinstance(arducopter.get(axis), Mapping) and "margins_current" in arducopter[axis]:
        return dict(arducopter[axis]["margins_current"]), None
    if model is None:
        return None, "no model identified"
    if not gains:
        return None, "the log records no gains for this axis"
    from identification import PlantModel
    from tuning import PID2DOF, loop_margins

    L = float(model["L"]) + float((model.get("extra") or {}).get("hold_delay", 0.0))
    b0 = float(model["b0"])
    try:
        if kind == "mcap" and {"Kp", "Ti"} <= set(gains):
            plant = PlantModel.from_tf([b0], [1.0, 0.0, 0.0], L)
            return _margins_dict(loop_margins(plant, PID2DOF(**dict(gains)))), None
        if kind == "ulog" and {"P", "I"} <= set(gains) and "a0" in model and gains["P"] > 0 and gains["I"] > 0:
            k = float(gains.get("K", 1.0))
            p, i, d = k * gains["P"], k * gains["I"], k * float(gains.get("D", 0.0))
            td = d / p
            tau = 1.0 / (2.0 * math.pi * float(gains.get("D_CUTOFF", 30.0)))
            pid = PID2DOF(Kp=p, Ti=p / i, Td=td, N=tau / td if td > 0 else 0.1)
            plant = PlantModel.from_tf([b0], [1.0, float(model["a0"])], L)
            return _margins_dict(loop_margins(plant, pid)), None
    except ValueError as exc:  # SpecError, ModelError: gains or model the loop cannot be built from
        return None, f"margins not computed: {exc}"
    return None, f"margins of {kind} gains {sorted(gains)} are not computed here"


def flight_summary(data: Mapping[str, Any], out: Mapping[str, Any], path: str | Path) -> dict[str, Any]:
    """Per axis: tracking error, rate spectrum, gains in force with margins, test to fly; for ``analyze``'s JSON.

    ``data`` is ``read_log``'s result and ``out`` ``analyze_log``'s (its ``axes`` and, for a DataFlash log,
    ``arducopter``). Reading the parameters may fail on a damaged file: the summary then says so.
    """
    from identification.readers import sniff_format

    kind = sniff_format(Path(path))
    try:
        gains, source = gains_in_force(path, kind)
    except Exception as exc:  # noqa: BLE001 - any reader failure of the parameter block: the rest of the report stands
        gains, source = {}, f"parameters not read ({type(exc).__name__}: {exc})"
    axes: dict[str, Any] = {}
    for axis, steps in data.items():
        entry = out["axes"].get(axis, {})
        model = entry.get("model") if "error" not in entry else None
        margins, why_no_margins = margins_in_force(kind, axis, model, gains.get(axis), out.get("arducopter"))
        axes[axis] = {"tracking": tracking_error(steps), "spectrum": rate_spectrum(steps), "gains": gains.get(axis),
                      "margins": margins, "margins_note": why_no_margins,
                      **test_to_fly(_advice_kind(kind, out.get("vehicle")), axis, entry.get("error"))}
    identified = [a for a, e in out["axes"].items() if "error" not in e]
    return {"kind": kind, "format": LOG_KINDS.get(kind, kind), "gains_source": source, "identified": identified,
            "axes": axes}
