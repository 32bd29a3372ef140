"""HTML reports with matplotlib plots (PNG embedded as base64): tune sessions and offline analyses.

Figures are built by ``figure_*`` functions (data in, ``Figure`` out) and only
``write_*_report`` writes files; numerics come from ``identification`` and
``tuning`` (python-control for the loop's frequency response).
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["figure_steps", "figure_fit", "figure_tradeoff", "figure_bode", "write_tune_report", "write_analyze_report",
           "figure_spectra", "flight_parts"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _legend(ax: Any, **kwargs: Any) -> None:
    """A legend only when something is labelled (matplotlib warns on stderr otherwise)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    _pyplot().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def figure_steps(axis: str, before: Any | None, after: Any | None, predicted: Any | None) -> Any:
    """Angle and effort of the tests before/after and the predicted response (time from the step)."""
    plt = _pyplot()
    fig, (ax_y, ax_u) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for rec, label, style in ((before, "before (measured)", "C0-"), (after, "after (measured)", "C1-")):
        if rec is None:
            continue
        t = rec.t - rec.t_step
        ax_y.plot(t, np.degrees(rec.y), style, lw=1, label=label)
        ax_u.plot(t, rec.u, style, lw=0.8, label=label)
    ref = after if after is not None else before
    if ref is not None:
        ax_y.plot(ref.t - ref.t_step, np.degrees(ref.r), "k:", lw=1, label="set-point")
        if ref.t_dist is not None:
            for ax in (ax_y, ax_u):
                ax.axvline(ref.t_dist - ref.t_step, color="0.6", ls="--", lw=0.8)
    if predicted is not None:
        ax_y.plot(predicted.t, np.degrees(predicted.y), "C2--", lw=1.2, label="predicted (design on model)")
        ax_u.plot(predicted.t, predicted.u, "C2--", lw=1.0, label="predicted")
    ax_y.set_ylabel(f"{axis} (deg)")
    ax_u.set_ylabel("effort u (V)")
    ax_u.set_xlabel("time from the set-point step (s)")
    _legend(ax_y, fontsize=8)
    ax_y.grid(alpha=0.3)
    ax_u.grid(alpha=0.3)
    return fig


def figure_fit(axis: str, data: Any, ident: Any) -> Any:
    """Measured angle vs the identified model's response to the same input."""
    from identification import model_response

    plt = _pyplot()
    t_model, y_model = model_response(data, ident)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(data.t, np.degrees(data.y), "C0-", lw=1, label="measured")
    ax.plot(t_model, np.degrees(y_model), "C3--", lw=1, label=f"model {ident.model.describe()} (R²={ident.fit_r2:.3f})")
    ax.set_xlabel("vehicle time (s)")
    ax.set_ylabel(f"{axis} (deg)")
    _legend(ax, fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def _search_curve(design: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(T, mu_bar, IAE_d) rows of the design's trade-off table, if it has one."""
    rows = getattr(getattr(design, "search", None), "tradeoff", None)
    if not rows:
        return None
    def col(key: str) -> np.ndarray:
        return np.array([np.nan if row.get(key) is None else float(row[key]) for row in rows])
    return col("T"), col("mu_bar"), col("IAE_d")


def figure_tradeoff(axis: str, design: Any) -> Any | None:
    """The T trade-off: robustness mu_bar and predicted IAE_d against T (``None`` without a search)."""
    curve = _search_curve(design)
    if curve is None:
        return None
    T, mu, iae = curve
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3))
    order = np.argsort(T)
    ax.plot(T[order], mu[order], "C0o-", ms=3, label="μ̄ (LMI robustness)")
    ax.set_xlabel("T (s)")
    ax.set_ylabel("μ̄")
    ax.axvline(design.T, color="C3", ls="--", lw=1, label=f"chosen T = {design.T:.3g} s")
    if np.any(np.isfinite(iae)):
        ax2 = ax.twinx()
        ax2.plot(T[order], iae[order], "C1s-", ms=3, label="IAE_d")
        ax2.set_ylabel("IAE_d (rad·s/V)")
    _legend(ax, fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    ax.set_title(f"{axis}: disturbance rejection vs robustness")
    return fig


def figure_bode(axis: str, model: Any, pid: Mapping[str, float] | None, assessment: Mapping[str, Any] | None, *,
                response: tuple[np.ndarray, np.ndarray] | None = None) -> Any:
    """Bode plot of the loop ``PID_y F G e^{-Ls}`` with the margins of the assessment.

    ``response`` ``(omega rad/s, L(jω) with the delay)`` plots a loop given by its frequency response
    instead (a firmware's cascade); ``pid`` is then not used.
    """
    plt = _pyplot()
    if response is None:
        import control

        from tuning import PID2DOF

        if pid is None:
            raise ValueError("figure_bode needs pid or response")
        loop = control.series(control.tf(PID2DOF(**pid).feedback_ss()), control.tf(model.num, model.den))
        w = np.logspace(-2, 3, 800)
        resp = control.frequency_response(loop, w)
        mag = np.abs(resp.complex).reshape(-1)
        phase = np.degrees(np.unwrap(np.angle(resp.complex).reshape(-1)) - w * model.L)  # the true delay, exactly
    else:
        w, loop_jw = (np.asarray(a).reshape(-1) for a in response)
        mag = np.abs(loop_jw)
        phase = np.degrees(np.unwrap(np.angle(loop_jw)))
    phase -= 360.0 * math.ceil(phase[0] / 360.0)  # start in (-360, 0]: integrators read -180/-270, not +90
    fig, (ax_m, ax_p) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    ax_m.semilogx(w, 20 * np.log10(mag), "C0-")
    ax_m.axhline(0, color="0.5", lw=0.8)
    ax_p.semilogx(w, phase, "C0-")
    ax_p.axhline(-180, color="0.5", lw=0.8)
    cross = np.flatnonzero(np.diff(np.sign(mag - 1.0)))
    for i in cross:  # gain crossovers: the phase margin is read there
        for ax in (ax_m, ax_p):
            ax.axvline(w[i], color="C3", ls=":", lw=0.8)
    ax_p.set_ylim(max(-540.0, float(phase.min()) - 10.0), min(90.0, float(phase.max()) + 10.0))
    if assessment:
        ax_m.set_title(bode_title(axis, assessment))
    ax_m.set_ylabel("|L| (dB)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("ω (rad/s)")
    for ax in (ax_m, ax_p):
        ax.grid(alpha=0.3, which="both")
    return fig


def bode_title(axis: str, assessment: Mapping[str, Any]) -> str:
    """The Bode plot's title: the margins under the names and digits the report's table uses."""
    pm, dm = assessment.get("PM_deg"), assessment.get("DM_s")
    if "GM_lower" in assessment or "GM_upper" in assessment:
        gm = (f"GM lower {_num(assessment.get('GM_lower'), '.3g')}, "
              f"GM upper {_num(assessment.get('GM_upper'), '.3g')}")
    else:
        gm = f"GM {_num(assessment.get('GM'), '.3g')}"
    return f"{axis} loop: PM {_num(pm, '.1f')} deg, DM {_num(dm, '.3f')} s, {gm}, Ms {_num(assessment.get('Ms'), '.2f')}"


def _num(value: Any, spec: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


_CSS = ("body{font-family:sans-serif;max-width:60em;margin:2em auto;color:#222}"
        "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:.2em .5em;text-align:right}"
        "th{background:#eee}img{max-width:100%}.kept{color:#070}.reverted,.skipped{color:#a00}")


def _img(fig: Any | None, alt: str) -> str:
    return "" if fig is None else f'<p><img alt="{html.escape(alt)}" src="data:image/png;base64,{_png(fig)}"></p>'


def _table(rows: list[list[str]], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _page(title: str, parts: list[str]) -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>{''.join(parts)}</body></html>\n")


_INDICES = ("IAE", "ITAE", "RMSE", "TV", "IAE_d", "overshoot_pct", "settling_s")
_TUNE_INDICES = (*_INDICES, "TV_hold")
_UNITS = {"IAE": "rad·s", "ITAE": "rad·s²", "RMSE": "rad", "TV": "V", "IAE_d": "rad·s/V", "overshoot_pct": "%",
          "settling_s": "s", "TV_hold": "V/s"}
TV_NOTE = ("TV, the total variation of the effort over the test (V), is predicted without sensor noise; the "
           "measured TV also holds the effort the sensor noise causes, all through the test, which is why it is "
           "far larger. TV_hold (V/s) measures that noise part on its own, while the set-point is held; the "
           "keep decision weighs TV_hold, not TV.")


def _head(k: str) -> str:
    return f"{k} ({_UNITS[k]})" if k in _UNITS else k


def write_tune_report(path: str | Path, result: Any, summary: Mapping[str, Any], *,
                      loop_response: Any = None) -> Path:
    """Write the HTML report of a tune session from its result alone; returns the path.

    ``result`` is the :class:`assistant.session.SessionResult` (its typed axis outcomes:
    records, identified axis, design, gains, margins, THE prediction, decision, writes);
    ``summary`` adds the session's files and timing (the CLI's JSON). ``loop_response``
    (the pipeline's ``loop_response(axis, model, gains, omega)``) draws the Bode plot of the loop the
    vehicle runs; ``None``: the 2-DOF PID of the gains on the model.
    """
    path = Path(path)
    parts = [f"<p>Vehicle {html.escape(str(summary.get('connect')))}; state <b>{html.escape(result.state.value)}</b>"
             + (f" ({html.escape(result.abort_reason or '')})" if result.abort_reason else "")
             + f"; vehicle time {_num(summary.get('vehicle_s'), '.1f')} s, wall {_num(summary.get('wall_s'), '.1f')} s."
             f" Log <code>{html.escape(str(summary.get('log')))}</code>, backup "
             f"<code>{html.escape(str(summary.get('backup')))}</code>. On the vehicle: "
             + html.escape(", ".join(f"{a} {o.on_vehicle}" for a, o in result.axes.items())) + ".</p>"]
    rows = []
    for axis, o in result.axes.items():
        dec = o.decision.decision if o.decision else "-"
        for label, m in (("before", o.before), ("predicted", o.predicted), ("after", o.after)):
            if m is None:
                continue
            rows.append([axis, f"<span class='{dec}'>{html.escape(dec)}</span>", label]
                        + [_num(getattr(m, k, None)) for k in _TUNE_INDICES])
    parts.append("<h2>Summary</h2>" + _table(rows, ["axis", "decision", "response", *map(_head, _TUNE_INDICES)])
                 + "<p>predicted: the design's closed loop on the identified model for the re-test as it ran "
                   "(the one prediction the summary and the JSON show). " + html.escape(TV_NOTE) + "</p>")
    for axis, o in result.axes.items():
        parts.append(f"<h2>{axis}</h2>")
        if o.decision:
            parts.append(f"<p><b>{html.escape(o.decision.decision)}</b>: {html.escape(o.decision.reason)}</p>")
        if o.gains:
            keys = list(o.gains)
            parts.append(_table([["original"] + [_num(o.original.get(k)) for k in keys],
                                 ["design"] + [_num(o.gains.get(k)) for k in keys]], ["", *keys]))
        if o.design is not None or o.margins is not None:
            m = o.margins
            mu = o.design.to_dict().get("mu_bar") if o.design is not None else None
            cells = [_num(getattr(o.design, "T", None)), _num(mu),
                     _num(m.pm_deg if m else None, ".1f"), _num(m.dm_s if m else None, ".3f"),
                     _num(m.gm_lower if m else None, ".3g"), _num(m.gm_upper if m else None, ".3g"),
                     _num(m.ms if m else None, ".2f")]
            parts.append(_table([cells], ["T (s)", "mu_bar", "PM (deg)", "DM (s)", "GM lower", "GM upper", "Ms"]))
        if o.writes:
            for label, plan in o.writes:
                steps = [st for st in plan.steps if st.axis == axis]
                parts.append(f"<p>writes ({html.escape(label)}), each prefix checked on the identified model: "
                             + html.escape(", ".join(f"{st.key}={st.value:.4g}" for st in steps)) + "</p>")
        if o.gate:
            parts.append("<p>gate: " + html.escape("; ".join(o.gate)) + "</p>")
        before, after = o.records.get("before"), o.records.get("after")
        response = o.prediction.response if o.prediction is not None else None
        if before is not None or after is not None:
            parts.append(_img(figure_steps(axis, before, after, response), f"{axis} steps"))
        if o.identified is not None and before is not None and hasattr(before, "to_step_data"):
            parts.append(_img(figure_fit(axis, before.to_step_data(), o.identified), f"{axis} model fit"))
        if o.design is not None:
            parts.append(_img(figure_tradeoff(axis, o.design), f"{axis} T trade-off"))
        if o.plant is not None and o.gains is not None:
            response = None
            if loop_response is not None:
                omega = np.logspace(-2, 3.5, 1200)
                response = (omega, loop_response(axis, o.plant, o.gains, omega))
            parts.append(_img(figure_bode(axis, o.plant, o.gains, _assessment(o.margins), response=response),
                              f"{axis} loop Bode"))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_page("mavtune tune report", parts), encoding="utf-8")
    return path


def _assessment(m: Any) -> dict[str, Any] | None:
    if m is None:
        return None
    return {"PM_deg": m.pm_deg, "DM_s": m.dm_s, "GM_lower": m.gm_lower, "GM_upper": m.gm_upper, "Ms": m.ms}


def write_analyze_report(path: str | Path, data: Mapping[str, Any], out: Mapping[str, Any],
                         fits: Mapping[str, Mapping[str, Any]]) -> Path:
    """Write the HTML report of ``mavtune analyze``; returns the path.

    ``fits`` maps each axis to its ``{"ident": IdentifiedAxis, "design": Design}`` (either may be absent).
    """
    path = Path(path)
    parts = [f"<p>Log <code>{html.escape(str(out.get('log')))}</code>.</p>"]
    for axis, entry in out["axes"].items():
        parts.append(f"<h2>{axis}</h2>")
        if entry.get("error"):
            parts.append(f"<p>{html.escape(entry['error'])}</p>")
        if entry.get("delay") and not entry.get("error"):
            parts.append(f"<p>{html.escape(_delay_line(entry['delay']))}</p>")
        for note in entry.get("notes", []):
            parts.append(f"<p>note: {html.escape(str(note))}</p>")
        tests = entry.get("tests", [])
        if tests:
            parts.append(_table([[_num(s["t_step"], ".2f")] + [_num(s.get(k)) for k in _INDICES] for s in tests],
                                ["t_step (s)", *_INDICES]))
        ident = fits.get(axis, {}).get("ident")
        if ident is not None:
            parts.append(_img(figure_fit(axis, data[axis], ident), f"{axis} model fit"))
        design = fits.get(axis, {}).get("design")
        if design is not None:
            d = entry["design"]
            keys = [k for k in ("Kp", "Ti", "Td", "beta", "gamma", "N", "alpha", "tau", "T", "IAE_d", "mu_bar") if k in d]
            parts.append("<p>proposed gains:</p>" + _table([[_num(d[k]) for k in keys]], keys))
            parts.append(_img(figure_tradeoff(axis, design), f"{axis} T trade-off"))
            parts.append(_img(figure_bode(axis, design.model, design.pid.to_dict(), entry.get("assessment")),
                              f"{axis} loop Bode"))
    parts += vehicle_proposal_parts(out)
    parts += flight_parts(out.get("flight"))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_page("mavtune analyze report", parts), encoding="utf-8")
    return path


def _delay_line(delay: Mapping[str, float]) -> str:
    return (f"delay designed for: {delay['design_s']:.4f} s (fit {delay['fit_s']:.4f} s + hold {delay['hold_s']:.4f} s)")


def vehicle_proposal_parts(out: Mapping[str, Any]) -> list[str]:
    """HTML of a vehicle log's one proposal, in its own parameters (``out[out["vehicle"]]``): per axis the
    current and proposed values (the text's ``.4g``), the margins and the delay designed for, or why none."""
    vehicle = out.get("vehicle")
    proposal = out.get(vehicle) if vehicle else None
    if not isinstance(proposal, Mapping):
        return []
    parts = [f"<h2>Proposal: {html.escape(str(vehicle))} parameters</h2>"]
    if isinstance(proposal.get("error"), str):
        return parts + [f"<p>{html.escape(proposal['error'])}</p>"]
    for axis, o in proposal.items():
        if not isinstance(o, Mapping):
            continue
        if o.get("error"):
            parts.append(f"<p>{html.escape(axis)}: {html.escape(str(o['error']))}</p>")
            continue
        cur = o.get("current") or {}
        rows = [[html.escape(k), _num(cur.get(k)), _num(v)] for k, v in o["proposed"].items()]
        m = o.get("margins_proposed") or {}
        parts.append(f"<h3>{html.escape(axis)}</h3>" + _table(rows, ["parameter", "current", "proposed"])
                     + f"<p>margins PM {_num(m.get('PM_deg'), '.0f')} deg, GM {_num(m.get('GM'), '.2f')}"
                     + (f"; {html.escape(_delay_line(o['delay']))}" if o.get("delay") else "") + "</p>")
    return parts


def figure_spectra(flight: Mapping[str, Any]) -> Any | None:
    """Welch PSD of the body rate per axis (``assistant.loghealth.rate_spectrum``), log scale; ``None`` without one."""
    axes = {a: f["spectrum"] for a, f in (flight.get("axes") or {}).items() if f.get("spectrum")}
    if not axes:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for axis, sp in axes.items():
        f, p = np.asarray(sp["f_hz"]), np.asarray(sp["psd"])
        ax.semilogy(f[1:], np.maximum(p[1:], 1e-16), lw=1, label=f"{axis} ({sp['source']}, rms {sp['rms']:.3g} rad/s)")
    first = next(iter(axes.values()))
    ax.axvline(first["rms_above_hz"], color="0.5", ls=":", lw=0.8)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("rate PSD ((rad/s)²/Hz)")
    ax.set_title("noise and vibration: body-rate spectra in flight (Welch)")
    _legend(ax, fontsize=8)
    ax.grid(alpha=0.3, which="both")
    return fig


def flight_parts(flight: Mapping[str, Any] | None) -> list[str]:
    """HTML of the flight summary: tracking, rate noise, gains in force and margins, and the test to fly per axis."""
    if not flight:
        return []
    parts = [f"<h2>The flight</h2><p>{html.escape(str(flight.get('format')))} log; gains from "
             f"{html.escape(str(flight.get('gains_source')))}; identified: "
             f"{html.escape(', '.join(flight.get('identified') or []) or 'no axis')}.</p>"]
    rows = []
    for axis, f in (flight.get("axes") or {}).items():
        tr, sp, m = f.get("tracking") or {}, f.get("spectrum") or {}, f.get("margins") or {}
        gains = ", ".join(f"{k}={_num(v)}" for k, v in (f.get("gains") or {}).items()) or "-"
        rows.append([axis, _num(tr.get("rms")), _num(tr.get("max_abs")), html.escape(str(tr.get("unit", "-"))),
                     _num(sp.get("rms")), _num(sp.get("rms_above")), _num(sp.get("peak_hz"), ".3g"), html.escape(gains),
                     _num(m.get("PM_deg"), ".1f"), _num(m.get("GM"), ".3g"), _num(m.get("Ms"), ".2f")])
    parts.append(_table(rows, ["axis", "tracking rms", "max |e|", "unit", "rate rms (rad/s)", "rms > 10 Hz", "peak (Hz)",
                               "gains in force", "PM (deg)", "GM", "Ms"]))
    parts.append(_img(figure_spectra(flight), "rate spectra"))
    for axis, f in (flight.get("axes") or {}).items():
        if f.get("why_not_identified") != "identified":
            parts.append(f"<h3>{axis}: not identified</h3><p>Why: {html.escape(str(f.get('why_not_identified')))}</p>"
                         f"<p>Test to fly: {html.escape(str(f.get('test')))}</p>")
        elif f.get("margins_note"):
            parts.append(f"<p>{axis}: {html.escape(str(f['margins_note']))}</p>")
    return parts
