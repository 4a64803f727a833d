"""The `ppjax` command line: a thin layer over the public API. It runs in float64."""

from __future__ import annotations

import argparse
import sys


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return values


def _plane(text: str) -> list[float]:
    return _floats(text, 4, "--plane (nx,ny,nz,d)")


def _params(path):
    from ._params import BallParams, load_params

    return BallParams() if path is None else load_params(path)


def _cmd_simulate(args) -> int:
    from ._data import save_trajectories
    from ._synth import generate

    traj = generate(
        args.n,
        params=_params(args.params),
        seed=args.seed,
        rate_hz=args.rate_hz,
        noise_m=args.noise_m,
        spin_max=args.spin_max,
        jitter_s=args.jitter_s,
        drop_prob=args.drop_prob,
        outlier_prob=args.outlier_prob,
        plane=args.plane,
    )
    save_trajectories(traj, args.out)
    print(f"wrote {args.out}")
    print(traj.describe())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ppjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="generate a synthetic set of shots with ground truth (NPZ)")
    sim.add_argument("--n", type=int, default=200, help="number of trajectories")
    sim.add_argument("--out", required=True, help="output NPZ")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--rate-hz", type=float, default=200.0, help="camera rate [Hz]")
    sim.add_argument("--noise-m", type=float, default=0.002, help="position noise std per axis [m]")
    sim.add_argument("--spin-max", type=float, default=600.0, help="largest spin magnitude [rad/s]")
    sim.add_argument("--jitter-s", type=float, default=0.0, help="timestamp jitter std [s]")
    sim.add_argument("--drop-prob", type=float, default=0.0, help="probability that a capture is missing")
    sim.add_argument("--outlier-prob", type=float, default=0.0, help="probability that a capture is an outlier")
    sim.add_argument("--params", help="BallParams JSON (default: the sourced defaults)")
    sim.add_argument("--plane", type=_plane, help="hitting plane nx,ny,nz,d (default: behind the far table end)")
    sim.set_defaults(func=_cmd_simulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as err:
        print(f"ppjax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
