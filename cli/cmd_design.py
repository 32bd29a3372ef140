"""``mavtune design`` and ``mavtune evaluate``: the paper's 2-DOF PID from a model, and any PID's figures."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from typing import Any

from cli.common import CliError, add_json_flag, emit_json, status, to_float_list

__all__ = ["register"]

_PID_FIELDS = ("Kp", "Ti", "Td", "beta", "gamma", "N", "alpha", "tau")
_COMPARE_FIELDS = ("PM_deg", "GM_lower", "GM_upper", "Ms", "noise_gain", "mu_bar", "TV", "stable")  # + IAE_d


def register(subparsers) -> None:
    d = subparsers.add_parser("design", help="2-DOF PID gains from a model (the paper's UDE structure, optimized)",
                              description="Design the paper's UDE-based 2-DOF PID for a plant model: by default its free "
                                          "parameters minimize IAE_d with the true delay under Ms, noise and margin bounds "
                                          "(--method ude-opt); --method paper reproduces the paper's Table 1 and T rule.")
    _model_options(d)
    d.add_argument("--method", choices=("ude-opt", "paper"), default=None,
                   help="ude-opt (default; --T/--iae-d imply paper) or paper (Table 1 with the T rule of Remark 5)")
    g = d.add_argument_group("reference model (set-point response)")
    g.add_argument("--settling", type=float, metavar="S", help="2%% settling time in s (ts = 4/(zeta wn))")
    g.add_argument("--zeta", type=float, default=1.0, help="damping ratio of the reference model (default 1)")
    g.add_argument("--a0m", type=float, help="reference model a0m (instead of --settling)")
    g.add_argument("--a1m", type=float, help="reference model a1m (second-order plants)")
    g = d.add_argument_group("disturbance rejection vs robustness (the filter T)")
    g.add_argument("--T", dest="T", default=None, metavar="VALUE|auto",
                   help="UDE filter time constant in s, or 'auto' (default auto unless --iae-d)")
    g.add_argument("--iae-d", type=float, metavar="TARGET", help="target IAE_d of eq. (25); sets T")
    g.add_argument("--mu-min", type=float, metavar="M", help="auto: minimum mu_bar of Theorem 1 (default: none)")
    g.add_argument("--pm-min", type=float, default=30.0, metavar="DEG", help="auto: minimum phase margin (default 30)")
    g.add_argument("--dm-min", type=float, metavar="S", help="auto: minimum delay margin in s (default half the delay)")
    g.add_argument("--gm-min", type=float, default=2.0, metavar="K", help="auto: minimum gain margin factor both ways (default 2)")
    g.add_argument("--ms-max", type=float, default=1.4, metavar="M",
                   help="ude-opt: largest maximum sensitivity Ms, in (1, 2] (default 1.4)")
    g.add_argument("--robust", action="store_true",
                   help="ude-opt: the constraints hold at the 4 corners of the model file's 95%% (b0, L) box")
    g.add_argument("--unmodelled-lag", type=float, metavar="TAU",
                   help="ude-opt: the model is a reduction; the true process is at worst model/(TAU s + 1): "
                        "Ms, noise and margins hold on both (default: a model file's 'unmodelled' bound, else none)")
    g.add_argument("--as-robust-as", metavar="Kp=..,Ti=..,...",
                   help="ude-opt: gains (as --pid of evaluate, e.g. a rule's) the design must be at least as robust as: "
                        "their own Ms and noise gain on the model (over its unmodelled bound) replace --ms-max and "
                        "--noise-max, and at each corner (--robust's box, the model file's richer fit) theirs there bound "
                        "the design's")
    g.add_argument("--u-max", type=float, metavar="V",
                   help="ude-opt: actuator limit for the peak effort of the commanded --step (default: reported only)")
    g.add_argument("--step", type=float, default=1.0, metavar="R",
                   help="ude-opt: commanded set-point step for the peak effort, output units (default 1)")
    g = d.add_argument_group("filters and noise")
    g.add_argument("--N", dest="N", type=float, help="derivative filter factor of eq. (38) (default 0.1 or what the noise limit needs)")
    g.add_argument("--tau", type=float, help="lag of F(s) in s (default by the noise rule, docs/tuning.md)")
    g.add_argument("--noise-max", type=float, default=1.0, metavar="V",
                   help="effort noise allowed per sensor step, V (default 1): max|C S| x step (ude-opt), "
                        "high-frequency gain x step (paper)")
    d.add_argument("--compare", metavar="LIST",
                   help="classic tunings side by side: zn,amigo,simc,imc (ude-opt also shows the paper's design)")
    d.add_argument("--plot", metavar="FILE.png", help="write step responses, Bode and (auto) trade-off plots")
    add_json_flag(d)
    d.set_defaults(func=_run_design)

    e = subparsers.add_parser("evaluate", help="margins, mu_bar and simulated indices of given 2-DOF PID gains",
                              description="Evaluate any 2-DOF PID on a model: the same figures design prints.")
    _model_options(e)
    e.add_argument("--pid", required=True, metavar="Kp=..,Ti=..,...",
                   help="gains Kp,Ti,Td,beta,gamma,N[,alpha,tau] as name=value pairs separated by commas")
    add_json_flag(e)
    e.set_defaults(func=_run_evaluate)


def _model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("plant model G(s) e^(-Ls)")
    g.add_argument("--num", nargs="+", metavar="C", help="numerator coefficients, highest power first")
    g.add_argument("--den", nargs="+", metavar="C", help="denominator coefficients, highest power first (order 1 or 2)")
    g.add_argument("--delay", default="0", metavar="L", help="input delay in s (default 0)")
    g.add_argument("--model-file", metavar="FILE|-", help="identified-model JSON (an axis object or {'axes': {...}})")
    g.add_argument("--axis", help="axis to take from a multi-axis model file")
    p.add_argument("--delta", type=float, default=1.0, help="H-infinity level of Theorem 1 for mu_bar (default 1)")
    p.add_argument("--quantization-deg", type=float, default=0.04, help="sensor step for the effort noise, deg (default 0.04)")


def _load_model(args):
    from identification.models import PlantModel

    if args.model_file:
        if args.num or args.den:
            raise CliError("give either --model-file or --num/--den, not both")
        try:
            text = sys.stdin.read() if args.model_file == "-" else open(args.model_file, encoding="utf-8").read()
        except OSError as exc:
            raise CliError(f"--model-file: cannot read {args.model_file}: {exc.strerror}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CliError(f"--model-file: not JSON ({exc.msg} at line {exc.lineno})") from None
        if isinstance(data, dict) and isinstance(data.get("axes"), dict):
            axes = data["axes"]
            if args.axis:
                if args.axis not in axes:
                    raise CliError(f"--axis {args.axis!r} not in the model file (has {', '.join(axes) or 'none'})")
                data = axes[args.axis]
            elif len(axes) == 1:
                data = next(iter(axes.values()))
            else:
                raise CliError(f"the model file has several axes ({', '.join(axes)}): choose one with --axis")
            if isinstance(data, dict) and isinstance(data.get("model"), dict):
                data = data["model"]
        model = PlantModel.from_dict(data)
        # An identified L excludes the sample hold; the sampled controller also sees
        # its half sample (docs/interfaces.md), as `mavtune tune` designs it.
        extra = data.get("extra") if isinstance(data, dict) else None
        hold = extra.get("hold_delay") if isinstance(extra, dict) else None
        shift = 0.0
        if isinstance(hold, (int, float)) and 0 < hold < 1:
            shift = float(hold)
            model = model.with_delay(model.L + shift)
            status(f"delay: identified {model.L - hold:.4g} s + sample hold {hold:.4g} s")
        args._box = _box_of(data, shift)
        args._unmodelled = _unmodelled_of(data, PlantModel.from_dict(data))
        if shift and args._unmodelled is not None and args._unmodelled.reference is not None:
            num, den, L_ref = args._unmodelled.reference  # the richer fit sees the same sample hold
            args._unmodelled = replace(args._unmodelled, reference=(num, den, L_ref + shift))
        return model
    if not args.num or not args.den:
        raise CliError("give the plant as --num ... --den ... [--delay L] or --model-file FILE")
    delay = to_float_list("--delay", [args.delay])[0]
    model = PlantModel.from_tf(to_float_list("--num", args.num), to_float_list("--den", args.den), delay)
    _check_scale(model)
    return model


# Plant coefficients the design and the margins are verified on (1e-6..1e6 measured): beyond,
# their frequency grids and solvers meet overflow or empty ranges instead of a model.
COEFF_RANGE = (1e-6, 1e6)


def _check_scale(model) -> None:
    """Refuse ``--num``/``--den`` whose monic coefficients are outside :data:`COEFF_RANGE`, naming the range."""
    lo, hi = COEFF_RANGE
    n = 2 if model.a1 is not None else 1
    b0 = abs(model.b0)
    if not lo <= b0 <= hi:
        raise CliError(f"--num: the plant gain b0 = {model.b0:g} (1/s^{n} per unit input, after dividing by the "
                       f"leading --den coefficient) is outside the {lo:g}..{hi:g} mavtune designs for: rescale the input "
                       f"or output units")
    for name, v in (("a0", model.a0), ("a1", model.a1), ("b1", model.b1)):
        if v is not None and v != 0 and not lo <= abs(v) <= hi:
            raise CliError(f"--den/--num: the coefficient {name} = {v:g} is outside the {lo:g}..{hi:g} (or 0) mavtune "
                           f"designs for: rescale the time unit")


def _unmodelled_of(data, model=None):
    """The model file's unmodelled-dynamics bound (``{"unmodelled": {"lag_s": T}}`` or a ``weight``), or None.

    With the identified ``model`` (as fitted, before the hold shift), the richer fit the identification reports
    with the bound (``reference_lag``, ``reference_lags``, ``reference_L``, ``gain_ratio``, when ``significant``)
    becomes a plant the design holds its constraints on too (``tuning.Unmodelled.from_identification``).
    """
    from tuning import SpecError, Unmodelled

    u = data.get("unmodelled") if isinstance(data, dict) else None
    if u is None:
        return None
    if not isinstance(u, dict) or not ({"lag_s", "weight"} & set(u)):
        raise CliError("--model-file: 'unmodelled' must be an object with lag_s (s) and/or weight ([num, den])")
    try:
        if model is not None:
            return Unmodelled.from_identification(u, model, source="model file")
        w = u.get("weight") is not None
        return Unmodelled(lag_s=u.get("lag_s"), weight=u.get("weight"), gain_max=u.get("gain_max") if w else None,
                          phase_lag_max=u.get("phase_lag_max") if w else None, source="model file")
    except SpecError as exc:
        raise CliError(f"--model-file: unmodelled: {exc}") from None


def _box_of(data, shift: float):
    """The 95 % (b0, L) box of an identified-model JSON, L shifted by the hold; None if absent: ``extra["box_ci"]``
    (``mavtune identify``'s, each with the model's other parameters held, ``identification.box``), else ``b0_ci`` and
    ``L_ci`` (an SOPTD's b0 by its static gain's interval where b0 and a0 trade off,
    ``identification.box_b0_interval``)."""
    if not isinstance(data, dict):
        return None
    b: Any = data.get("b0_ci")  # None or a non-pair raises TypeError/ValueError below
    L: Any = data.get("L_ci")
    try:
        (b_lo, b_hi), (l_lo, l_hi) = (float(v) for v in b), (float(v) for v in L)
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (b_lo, b_hi, l_lo, l_hi)):
        return None
    from identification.box import box_b0_interval, box_of

    held = box_of(data)  # mavtune identify's: each interval with the model's other parameters held
    if held is not None:
        (b_lo, b_hi), (l_lo, l_hi) = held
    elif isinstance(data.get("b0"), (int, float)) and not isinstance(data.get("b0"), bool):
        b_lo, b_hi = box_b0_interval(float(data["b0"]), (b_lo, b_hi), data.get("extra"))
    return (b_lo, b_hi), (max(l_lo, 0.0) + shift, l_hi + shift)


def _check_range(name: str, value, lo: float, hi: float, *, lo_open: bool = False) -> None:
    """Refuse an option outside its range up front, naming the range."""
    if value is None:
        return
    bad = not math.isfinite(value) or value > hi or value < lo or (lo_open and value == lo)
    if bad:
        raise CliError(f"{name} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value:g}")


def _reference(args, order: int):
    from tuning import ReferenceModel

    if args.a0m is not None:
        if args.settling is not None:
            raise CliError("give either --settling or --a0m/--a1m, not both")
        if order == 2 and args.a1m is None:
            raise CliError("a second-order plant needs --a1m with --a0m")
        return ReferenceModel(args.a0m, args.a1m if order == 2 else None)
    if args.settling is None:
        raise CliError("give the set-point specification: --settling S [--zeta Z] or --a0m A [--a1m B]")
    return ReferenceModel.from_settling(args.settling, args.zeta, order=order)


def _parse_pid(text: str, option: str = "--pid"):
    from tuning import PID2DOF

    by_lower_name = {f.lower(): f for f in _PID_FIELDS}
    values = {}
    for part in text.split(","):
        if not part.strip():
            continue
        if "=" not in part:
            raise CliError(f"{option}: {part.strip()!r} is not name=value")
        name, val = (s.strip() for s in part.split("=", 1))
        match = by_lower_name.get(name.lower())
        if match is None:
            raise CliError(f"{option}: unknown gain {name!r} (known: {', '.join(_PID_FIELDS)})")
        values[match] = to_float_list(f"{option} {match}", [val])[0]
    for need in ("Kp", "Ti"):
        if need not in values:
            raise CliError(f"{option}: {need} is required")
    return PID2DOF(**values)


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf"
        if math.isnan(v):
            return "nan"
        return f"{v:.{digits}g}"
    return str(v)


def _db(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if v <= 0:
        return "-inf dB"
    if math.isinf(v):
        return "inf dB"
    return f"{20 * math.log10(v):+.1f} dB"


def _print_figures(d: dict, out) -> None:
    out.write("gains   " + "  ".join(f"{k}={_fmt(d[k])}" for k in _PID_FIELDS) + "\n")
    if not d["stable"]:
        # An unstable loop has no margins, Ms or responses worth printing.
        out.write("margins UNSTABLE with the true delay: no margins, Ms or simulated indices (they would mean nothing)\n")
    else:
        out.write(f"margins stable  PM={_fmt(d['PM_deg'], 3)} deg  DM={_fmt(d['DM_s'], 3)} s  "
                  f"GM lower={_fmt(d['GM_lower'], 3)} ({_db(d['GM_lower'])}) upper={_fmt(d['GM_upper'], 3)} "
                  f"({_db(d['GM_upper'])})  Ms={_fmt(d['Ms'], 3)}  Mt={_fmt(d.get('Mt'), 3)}\n")
    out.write(f"LMI     mu_bar={_fmt(d['mu_bar'])} at delta={_fmt(d['delta'])}"
              + (f"  ({d['lmi_error']})" if d.get("lmi_error") else "") + "\n")
    out.write(f"noise   hf gain={_fmt(d['hf_gain'])} V/rad  effort per {_fmt(d['quantization_deg'])} deg step={_fmt(d['effort_noise_V'], 3)} V"
              f"  max|C S|={_fmt(d['noise_gain'])}\n")
    if d["stable"]:
        iae_d = d.get("IAE_d_sim", d["IAE_d"])
        out.write(f"sim     set-point IAE={_fmt(d['IAE'])} ITAE={_fmt(d['ITAE'])} RMSE={_fmt(d['RMSE'])} overshoot={_fmt(d['overshoot_pct'], 3)} %"
                  f"  settling={_fmt(d['settling_s'], 3)} s  peak effort={_fmt(d['u_peak'], 3)} V"
                  f" (step {_fmt(d['scenario']['r_step'])})\n")
        out.write(f"        disturbance IAE_d={_fmt(iae_d)} ITAE_d={_fmt(d['ITAE_d'])} RMSE_d={_fmt(d['RMSE_d'])}  TV={_fmt(d['TV'])}"
                  f"  (d step {_fmt(d['scenario']['d_step'])} at {_fmt(d['scenario']['d_time'], 3)} s)\n")
    out.write(f"warnings {'; '.join(d.get('warnings', [])) or 'none'}\n")
    for n in d.get("notes", []):
        if n not in d.get("warnings", []):
            out.write(f"note    {n}\n")


def _compare_row(method: str, figures: dict, iae_d: float) -> dict:
    """One row of the side-by-side table from a design's or an evaluation's figures."""
    row = {"method": method, **{k: figures[k] for k in _PID_FIELDS + _COMPARE_FIELDS}}
    row["IAE_d"] = iae_d
    return row


def _table(rows: list[dict], cols: list[str], out) -> None:
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in cols]
    out.write("  ".join(c.rjust(w) for c, w in zip(cols, widths)) + "\n")
    for r in rows:
        out.write("  ".join(_fmt(r.get(c)).rjust(w) for c, w in zip(cols, widths)) + "\n")


def _run_design(args) -> int:
    args._box = None
    args._unmodelled = None
    _check_range("--unmodelled-lag", args.unmodelled_lag, 0.0, 1e6, lo_open=True)
    _check_range("--ms-max", args.ms_max, 1.0, 2.0, lo_open=True)
    _check_range("--pm-min", args.pm_min, 0.0, 89.0)
    _check_range("--gm-min", args.gm_min, 1.0, 100.0)
    _check_range("--noise-max", args.noise_max, 0.0, 1e6, lo_open=True)
    _check_range("--zeta", args.zeta, 0.0, 10.0, lo_open=True)
    _check_range("--quantization-deg", args.quantization_deg, 0.0, 90.0, lo_open=True)
    _check_range("--delta", args.delta, 0.0, 1e6, lo_open=True)
    _check_range("--u-max", args.u_max, 0.0, 1e9, lo_open=True)
    if args.step is not None and (not math.isfinite(args.step) or args.step == 0):
        raise CliError(f"--step must be a finite non-zero set-point step, got {args.step:g}")
    model = _load_model(args)
    ref = _reference(args, model.order)
    T = args.T
    if T is not None and T.lower() != "auto":
        T = to_float_list("--T", [T])[0]
    if args.iae_d is not None and T is not None:
        raise CliError("give either --T or --iae-d, not both")
    method = args.method
    fixed = (T is not None and T != "auto") or args.iae_d is not None
    if method is None:
        method = "paper" if fixed else "ude-opt"
    if method == "ude-opt" and fixed:
        raise CliError("--T and --iae-d fix the paper's design: add --method paper (or leave T automatic)")
    box = None
    if args.robust:
        if method != "ude-opt":
            raise CliError("--robust needs --method ude-opt")
        box = args._box
        if box is None:
            raise CliError("--robust needs a --model-file with 95 % intervals b0_ci and L_ci (from mavtune identify)")
    unmodelled = args._unmodelled
    if args.unmodelled_lag is not None:
        from tuning import Unmodelled

        unmodelled = Unmodelled(lag_s=args.unmodelled_lag, source="--unmodelled-lag")
    if unmodelled is not None and method != "ude-opt":
        raise CliError("an unmodelled-dynamics bound (--unmodelled-lag or the model file's) needs --method ude-opt")
    if unmodelled is not None and unmodelled.source == "model file":
        status(f"unmodelled dynamics from the model file: {unmodelled.to_dict()}")
    as_robust_as = None
    if args.as_robust_as is not None:
        if method != "ude-opt":
            raise CliError("--as-robust-as needs --method ude-opt")
        as_robust_as = _parse_pid(args.as_robust_as, "--as-robust-as")
    from tuning import design, evaluate

    status(f"designing for {model.describe()} ({method}) ...")
    des = design(model, ref, method=method, T=T, iae_d=args.iae_d, delta=args.delta, mu_min=args.mu_min,
                 pm_min_deg=args.pm_min, dm_min_s=args.dm_min, gm_min=args.gm_min, N=args.N, tau=args.tau,
                 quantization_deg=args.quantization_deg, effort_noise_max_V=args.noise_max, noise_max_V=args.noise_max,
                 ms_max=args.ms_max, box=box, r_step=args.step, u_max=args.u_max, unmodelled=unmodelled,
                 as_robust_as=as_robust_as)
    out = des.to_dict()
    compare: list[dict[str, Any]] = []
    if args.compare:
        from tuning.classic import classic_tunings

        names = [n.strip().lower() for n in args.compare.split(",") if n.strip()]
        if des.method == "ude-opt":
            try:
                paper = design(model, ref, method="paper", delta=args.delta, pm_min_deg=args.pm_min, dm_min_s=args.dm_min,
                               gm_min=args.gm_min, quantization_deg=args.quantization_deg,
                               effort_noise_max_V=args.noise_max, tradeoff_points=0, scenario=des.evaluation.scenario)
                compare.append({"method": "paper", "applicable": True, "reason": "Table 1 with the T rule of Remark 5",
                                "pid": paper.pid.to_dict(), "evaluation": paper.evaluation.to_dict()})
            except ValueError as exc:
                compare.append({"method": "paper", "applicable": False, "reason": str(exc), "pid": None})
        for ct in classic_tunings(model, names):
            row = ct.to_dict()
            if ct.applicable:
                assert ct.pid is not None  # an applicable tuning carries its PID
                ev = evaluate(model, ct.pid, delta=args.delta, scenario=des.evaluation.scenario,
                              quantization_deg=args.quantization_deg)
                row["evaluation"] = ev.to_dict()
            compare.append(row)
        out["compare"] = compare
    if args.plot:
        from tuning.plots import save_design_plots

        out["plot"] = save_design_plots(des, args.plot, compare=compare)
        status(f"plots written to {out['plot']}")
    if args.json:
        emit_json(out)
        return 0
    w = sys.stdout
    w.write(f"model   {model.describe()}   reference a0m={_fmt(ref.a0m)} a1m={_fmt(ref.a1m)}"
            f" (settling ~{_fmt(ref.settling_estimate_s, 3)} s)\n")
    if des.method == "ude-opt":
        o = des.optimization
        assert o is not None  # a ude-opt design carries its optimization record
        met = o["met"]
        w.write(f"method  ude-opt: IAE_d minimized with the true delay, {o['structure']} parameters"
                f" ({'Table 1 row' if o['structure'] == 'table1' else 'feedback gains freed in the 2-DOF structure'})\n")
        w.write(f"        subject to Ms <= {_fmt(met['ms_max'])}, noise <= {_fmt(met['noise_max_V'])} V per sensor step, "
                f"PM >= {_fmt(met['pm_min_deg'])} deg, DM >= {_fmt(met['dm_min_s'], 3)} s, GM both ways >= {_fmt(met['gm_min'])}"
                + (f", mu_bar >= {_fmt(met['mu_min'])}" if met.get("mu_min") else "")
                + (f"; robust over b0 {o['box']['b0']}, L {o['box']['L']} (binding corner {o['binding_corner']})"
                   if o["robust"] else "") + "\n")
        if o.get("unmodelled"):
            u = o["unmodelled"]
            w.write("        held over the unmodelled dynamics ("
                    + (f"the process at worst model/({_fmt(u['lag_s'])} s + 1)" if u.get("lag_s") else "")
                    + ("; " if u.get("lag_s") and u.get("weight") else "")
                    + (f"multiplicative weight {u['weight']}" if u.get("weight") else "") + f", from {u['source']})\n")
        seed = next((e for e in o.get("seeds", []) if e["name"] == o.get("seed")), None)
        w.write(f"        started from {o.get('seed')}"
                + (f" (the rule detuned by k = {_fmt(seed['k'], 3)} to meet the bounds)" if seed and seed.get("k") else "")
                + f"; {sum(1 for e in o.get('seeds', []) if e['feasible'])} of {len(o.get('seeds', []))} seeds feasible\n")
        w.write(f"        binding: {'; '.join(o['binding']) or 'none'}"
                + (f"   RELAXED: {'; '.join(o['relaxed'])}" if o["relaxed"] else "")
                + ("" if o["feasible"] else "   INFEASIBLE (see notes)") + "\n")
        w.write(f"        UDE T equivalent {_fmt(des.T)} s; set-point weights fitted to the reference model "
                f"(rms error {_fmt(o['setpoint_fit']['fit_rms'], 3)})"
                # one peak effort is printed, the simulated one (sim line); here only its bound
                + (f"; peak effort of a {_fmt(o['r_step'])} step bounded by --u-max {_fmt(o['u_max'])} V" if o["u_max"] else "")
                + "\n")
    else:
        w.write(f"T       {_fmt(des.T)} s   IAE_d predicted (eq. 25) {_fmt(des.iae_d_predicted)}")
        if des.search is not None:
            w.write(f"   auto: smallest T meeting {json.dumps(des.search.constraints.to_dict())}\n")
            w.write(f"        binding just below: {'; '.join(des.search.binding)}\n")
        else:
            w.write("\n")
    _print_figures(out, w)
    if des.search is not None and des.search.tradeoff:
        w.write("\ntrade-off (IAE_d eq. 25; margins with the true delay; TV simulated)\n")
        _table(des.search.tradeoff, ["T", "IAE_d", "mu_bar", "PM_deg", "DM_s", "GM_lower", "GM_upper", "Ms",
                                     "effort_noise_V", "TV", "feasible"], w)
    if compare:
        w.write("\nother tunings on the same model (same scenario)\n")
        # the design's simulated IAE_d is IAE_d_sim (its IAE_d is the prediction)
        rows = [_compare_row(des.method, out, out["IAE_d_sim"])]
        rows += [_compare_row(c["method"], c["evaluation"], c["evaluation"]["IAE_d"]) for c in compare if c["applicable"]]
        _table(rows, ["method", "Kp", "Ti", "Td", "beta", "PM_deg", "GM_lower", "GM_upper", "Ms", "noise_gain",
                      "mu_bar", "IAE_d", "TV", "stable"], w)
        for c in compare:
            if not c["applicable"]:
                w.write(f"{c['method']}: not applicable: {c['reason']}\n")
    return 0


def _run_evaluate(args) -> int:
    from tuning import evaluate

    model = _load_model(args)
    pid = _parse_pid(args.pid)
    status(f"evaluating on {model.describe()} ...")
    ev = evaluate(model, pid, delta=args.delta, quantization_deg=args.quantization_deg)
    out = ev.to_dict()
    if args.json:
        emit_json(out)
        return 0
    sys.stdout.write(f"model   {model.describe()}\n")
    _print_figures(out, sys.stdout)
    return 0
