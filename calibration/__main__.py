"""`python -m ppjax.calibration fit IN [IN ...] --out P.json ...` (= `ppjax calibrate`): calibrate the ball
model on trajectory sets."""

from __future__ import annotations

import argparse
import json
import sys


def _plane(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--plane must be 4 comma-separated numbers, got {text!r}") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(
            f"--plane must be 4 comma-separated numbers nx,ny,nz,d, got {text!r}"
        )
    return values


FIT_HELP = "fit coefficients to trajectory sets and write a params JSON"


def build_parser() -> argparse.ArgumentParser:
    from ppjax._cli import DefaultsHelpFormatter

    parser = argparse.ArgumentParser(prog="python -m ppjax.calibration", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    add_fit_arguments(
        sub.add_parser("fit", help=FIT_HELP, description=FIT_HELP, formatter_class=DefaultsHelpFormatter)
    )
    return parser


# The numeric options of a fit: (flag, type, default, help); the help gets the default appended.
_NUMBERS = (
    ("--steps", int, 300, "Adam steps (trajectory fit, nll)"),
    ("--lr", float, 0.02, "Adam peak learning rate"),
    ("--polish", int, 20, "Gauss-Newton (fit, hit) / Newton (nll) iterations, after Adam where it runs"),
    ("--holdout", float, 0.2, "fraction of trajectories held out for the hitting-point error"),
    ("--seed", int, 0, "seed of the held-out split"),
    ("--delta", float, 3.0, "robust threshold in noise units (hit: in cm)"),
    ("--meas-std", float, 0.002, "camera noise the residuals are scaled by [m]"),
    ("--known-spin-std", float, 30.0, "std of the known spin's prior in the fit [rad/s]"),
    ("--trim", float, 10.0, "leave out trajectories with loss over TRIM x the median (0: keep all)"),
    ("--folds", int, 5, "k of the k-fold check"),
)
# `fit` keyword -> argparse destination, for the options passed through unchanged.
_PASSED = dict(
    init="init",
    free="free",
    loss="loss",
    leads="leads",
    steps="steps",
    lr="lr",
    polish="polish",
    holdout="holdout",
    seed="seed",
    plane="plane",
    robust="robust",
    delta="delta",
    meas_std="meas_std",
    spin_source="spin",
    spin_mode="known_spin_use",
    spin_std="known_spin_std",
    trim="trim",
    noise="noise",
    bounces="bounces",
    learned="learned",
    couplings="couplings",
)


def _choice(f: argparse.ArgumentParser, flag: str, choices: tuple, default, text: str) -> None:
    f.add_argument(flag, choices=choices, default=default, help=text)


def add_fit_arguments(f: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of a fit (`python -m ppjax.calibration fit`, `ppjax calibrate`): defined here only.

    Cheap: nothing is imported beyond the standard library until the command runs (`_cmd_fit`)."""
    f.add_argument(
        "inputs", nargs="+", metavar="IN", help="NPZ set, CSV, or folder of CSVs (several: joined)"
    )
    f.add_argument(
        "--out",
        required=True,
        help='output model JSON: the ball parameters and a "filter" section (ppjax.load_model, '
        "--params); the starting model where the fitted one is worse held-out",
    )
    f.add_argument(
        "--params",
        "--init",
        dest="init",
        metavar="MODEL",
        help="starting model file (also the frame: table height and extent; its filter section)",
    )
    f.add_argument(
        "--free",
        default=None,
        help="comma-separated coefficients to fit (default: k_d,k_m,a1,a2,b1,b2,e_z; where no spin is known "
        "k_d,a1,a2,e_z)",
    )
    _choice(
        f,
        "--loss",
        ("fit", "nll", "hit"),
        "fit",
        "fit: robust trajectory fit; nll: EKF innovation likelihood; hit: error of the fused "
        "hitting point at --leads through the tracker",
    )
    f.add_argument("--leads", default="0.1,0.2,0.3", help="leads [s] the hit loss scores")
    for flag, kind, default, text in _NUMBERS:
        f.add_argument(flag, type=kind, default=default, help=text)
    f.add_argument(
        "--plane",
        type=_plane,
        help="hitting plane nx,ny,nz,d (default: the set's own, else one per trajectory by the rule of "
        "ppjax evaluate: 0.15 s after the first bounce)",
    )
    f.add_argument(
        "--robust",
        choices=("huber", "cauchy", "l2"),
        default="huber",
        help="robust loss of the trajectory fit",
    )
    _choice(
        f,
        "--spin",
        ("auto", "measured", "truth", "none"),
        "auto",
        "known spin of the fit: the set's measured one, a synthetic set's truth, or none (auto: measured, "
        "else truth)",
    )
    _choice(
        f,
        "--known-spin-use",
        ("prior", "fixed", "free"),
        None,
        "how the known spin enters the fit (default: prior where one is known, else free)",
    )
    _add_check_arguments(f)
    f.set_defaults(func=_cmd_fit)
    return f


def _add_check_arguments(f: argparse.ArgumentParser) -> None:
    """The held-out check, the priors, the filter's noise levels and the report."""
    _choice(
        f,
        "--validate",
        ("auto", "kfold", "holdout", "off"),
        "auto",
        "held-out check of the fitted file against the starting one: k-fold below 60 trajectories, "
        "else the --holdout split (auto), or off",
    )
    _choice(
        f,
        "--hit-cov",
        ("auto", "off"),
        "auto",
        "the hitting point's covariance (hit_cov_scale, its growth and shape): fitted to the hit NEES of the "
        "fitting trajectories, moving no predicted point (auto), or the starting file's (off)",
    )
    _choice(
        f,
        "--spin-mixture",
        ("auto", "off"),
        "auto",
        "where the fitted spins form clusters (a launcher's settings), try them as spin modes, one filter per "
        "mode, kept where they predict better on the fitting trajectories (auto), or keep one spin "
        "prior mean (off: one filter per track)",
    )
    _choice(
        f,
        "--bounces",
        ("auto", "refit", "off"),
        "auto",
        "measure the set's bounces with the trajectory fit, where there are at least 10: the contact height "
        "where the flights before and after them meet (contact_offset), then, each bounce on its own (the "
        "filter before it, a flight fit after it), the model error and the velocity coefficients the "
        "trajectory fit left alone, the ones it fitted kept as the physical values (auto); refit: every "
        "velocity coefficient refitted to the bounces (the best prediction from the filter's state before a "
        "bounce, not the physical values); or off",
    )
    _choice(
        f,
        "--couplings",
        ("auto", "bounces", "flight"),
        "auto",
        "where the default free set leaves out the rebound's spin couplings a3, a4: measure them on the "
        "bounces from the filter's spin before each (bounces: what the tracker's own spin estimate answers), "
        "fit them with the flight (flight: the physical couplings), or make both files and keep the one that "
        "predicts the hitting point of the fitting trajectories better, guarded by a bootstrap (auto; the fit "
        "runs twice). An explicit --free decides alone",
    )
    _choice(
        f,
        "--learned",
        ("auto", "off"),
        "auto",
        "after the bounces' stages, fit the learned rebound (rebound 'learned': a small network correcting the "
        "physical rebound's outgoing velocity) to the measured bounces, kept where it predicts them better "
        "held out (5-fold over the bounces), and set the filter's rebound noise from the kept rebound's "
        "held-out residual (auto); or keep the physical rebound and its fitted model error (off)",
    )
    _choice(
        f,
        "--after-bounce",
        ("auto", "off"),
        "auto",
        "choose the acceleration noise after the bounce (accel_scale_after_bounce: the starting file's times 1, "
        "1.5, 2 or 3) by the hitting error of the fitting trajectories, kept at the starting file's unless a "
        "larger one predicts better with bootstrap support (auto), or keep the starting file's (off)",
    )
    _choice(
        f,
        "--sidespin",
        ("auto", "off"),
        "auto",
        "choose the sidespin prior's scale (sidespin_prior_scale: Part B predicts, before the bounce, under a "
        "sidespin prior 1, 3, 10 or 30 times wider) by the hitting error of the fitting trajectories, kept at "
        "the starting file's unless a wider one predicts better with bootstrap support (auto), or "
        "keep the starting file's (off)",
    )
    _choice(
        f,
        "--write",
        ("best", "fitted"),
        "best",
        "the model written to --out: the best of the held-out check (best), or the fitted one even where the "
        "check finds it worse than the starting one (fitted)",
    )
    f.add_argument(
        "--prior-weight",
        default="auto",
        help="weight of the coefficients' priors (0: none, maximum likelihood; auto: the residual variance "
        "factor)",
    )
    f.add_argument(
        "--noise",
        default="meas_std,accel_std,rebound_vel_std,rebound_spin_std",
        help="filter noise levels fitted for the model file's filter section (EKF likelihood; 'none': keep "
        "the starting file's)",
    )
    f.add_argument("--report", "--json", dest="json", metavar="JSON", help="also write the whole report here")


def _prior_weight(text: str):
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--prior-weight must be 'auto' or a number, got {text!r}") from None


def run_fit(args, say, progress: bool = True):
    """What `fit` does with its parsed `args`, but the printing: `calibrate`, then the model file written to
    `args.out`. **Returns:** `(FitResult, written)`, `written` as `FitResult.save` returns it."""
    from ._validate import calibrate

    res = calibrate(
        args.inputs,
        validate="none" if args.validate == "off" else args.validate,
        folds=args.folds,
        hit_cov=args.hit_cov,
        spin_mixture=args.spin_mixture,
        sidespin=args.sidespin,
        after_bounce=args.after_bounce,
        say=say,
        prior_weight=_prior_weight(args.prior_weight),
        progress=progress,
        **{kw: getattr(args, dest) for kw, dest in _PASSED.items()},
    )
    return res, res.save(args.out, force=args.write == "fitted")


def _cmd_fit(args) -> int:
    res, written = run_fit(args, lambda line: print(line, flush=True))
    print()
    print(res.report())
    what = {
        "fitted": "the fitted model",
        "coefficients": "the fitted coefficients with the starting filter settings",
        "initial": "the starting model",
    }[written]
    from ._validate import worse

    bad = res.validation is not None and worse(res.validation.scores)
    if res.validation is not None and written != "fitted":
        verdict = "predicts worse held-out" if bad else "is not the best held-out"
        print(f"\nthe fitted model {verdict}: wrote {what} to {args.out} (--write fitted: the fitted one)")
    elif bad:
        print(f"\nthe fitted model predicts worse held-out; --write fitted: wrote it to {args.out} anyway")
    else:
        print(f"\nwrote {what} to {args.out}")
    if args.json:
        from ppjax._atomic import write_text_atomic

        from ._report import to_json

        write_text_atomic(args.json, json.dumps(to_json(res), indent=2))
        print(f"wrote {args.json}")
    return 0


def register(sub) -> None:
    """Add `calibrate` to the `ppjax` command line (its `ppjax.commands` entry point): `fit` under its
    user-facing name. The command line checks the options and sets JAX up before it runs."""
    from ppjax._cli import DefaultsHelpFormatter

    cal = sub.add_parser(
        "calibrate",
        help=FIT_HELP,
        description=f"{FIT_HELP} (= python -m ppjax.calibration fit)",
        formatter_class=DefaultsHelpFormatter,
    )
    add_fit_arguments(cal)
    cal.set_defaults(func=_cmd_fit)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # before JAX is imported: --help and bad options answer at once
    import jax

    jax.config.update("jax_enable_x64", True)
    try:
        return args.func(args)
    except (ValueError, OSError) as err:
        print(f"calibration {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
