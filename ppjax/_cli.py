"""The `ppjax` command line: a thin layer over the public API. It runs in float64.

Nothing heavy is imported before the arguments are parsed and checked (`--help` and a bad option answer at
once): JAX, the model and the data loaders are imported inside the commands.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import zipfile
import zlib
from pathlib import Path


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default (where it has one that is not None and the help does not
    already say it): one style for every command, the plugins' too."""

    def _get_help_string(self, action):
        text = action.help or ""
        shown = "%(default)" in text or "default" in text.lower()
        if action.default not in (None, False, argparse.SUPPRESS) and not shown and action.option_strings:
            text += " (default: %(default)s)"
        return text


class _RawEpilogDefaultsFormatter(DefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the help, the epilog (a table) as written."""


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{what} must be {n} comma-separated numbers, got {text!r}"
        ) from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return values


def _int_at_least(lowest: int, what: str):
    """An argparse type: an integer `>= lowest`, else an error saying it must be `what`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = lowest - 1
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_count = _int_at_least(0, "a whole number >= 0")


def _plane(text: str) -> list[float]:
    return _floats(text, 4, "--plane (nx,ny,nz,d)")


def _model(path):
    """The whole model of the file `--params` (ball and filter; defaults for what it does not hold)."""
    from ._model.model import Model, load_model

    return Model() if path is None else load_model(path)


def _cmd_simulate(args) -> int:
    from ._data.sets import save_trajectories
    from ._data.synth import simulate

    traj = simulate(
        args.n,
        params=_model(args.params).params,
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


def _load_set(path, plane):
    """A trajectory set and the plane to use: `--plane` if given, else the set's own."""
    from ._data.sets import load_trajectories
    from ._run.boundary import validate_plane

    traj = load_trajectories(path)
    if plane is None:
        plane = traj.plane
    if plane is None:
        raise ValueError(f"{path}: the set has no hitting plane; pass --plane nx,ny,nz,d")
    return traj, validate_plane(plane, len(traj))


def _cmd_track(args) -> int:
    """Track every trajectory of the set, `--chunk` at a time (one compile), streaming the results to the NPZ.

    Memory stays bounded by the chunk, not the set: see `ppjax._data.chunks` for the bound.
    """
    from ._data.chunks import open_rows, track_to_npz

    model = _model(args.params)
    with open_rows(args.input) as rows:
        n = rows.n
        if args.plane is None and rows.shared_plane is None and not rows.has("plane"):
            raise ValueError(f"{args.input}: the set has no hitting plane; pass --plane nx,ny,nz,d")
        counts = track_to_npz(
            model,
            rows,
            args.out,
            plane=args.plane,
            chunk=args.chunk,
            use_measured_spin=args.spin == "measured",
        )
    print(f"wrote {args.out}: {n} trajectories, status {counts}")
    return 0


def _baselines(text: str) -> tuple[str, ...]:
    baselines = tuple(b for b in text.split(",") if b) if text else ()
    unknown = sorted(set(baselines) - {"poly", "nospin", "oracle"})
    if unknown:
        raise ValueError(f"--baselines: unknown {unknown}; known: poly, nospin, oracle")
    return baselines


def _cmd_evaluate(args) -> int:
    """Table I, error against lead time with baselines, consistency and spin error, per input set.

    The JSON is rewritten (atomically) after each set: a run that fails on a later set leaves the sets it
    finished, marked `"complete": false`.
    """
    import json

    from ._atomic import write_text_atomic
    from ._data.sets import load_trajectories
    from ._eval.evaluate import evaluate_set
    from ._eval.report import format_report

    model = _model(args.params)
    baselines = _baselines(args.baselines)
    results = []
    for k, path in enumerate(args.inputs):
        traj = load_trajectories(path)
        name = Path(path).stem if Path(path).is_file() else Path(path).name
        res = evaluate_set(
            traj,
            model,
            plane=args.plane,
            use_measured_spin=args.spin == "measured",
            chunk=args.chunk,
            baselines=baselines,
            progress=not args.quiet,
            name=name,
        )
        res["summary"]["input"] = str(path)
        print(format_report(res["summary"], rows=args.rows))
        print()
        if args.plots:
            from ._eval.plots import save_figures

            for f in save_figures(res, args.plots, prefix=name):
                print(f"wrote {f}")
        results.append(res["summary"])
        if args.json:
            doc = {"complete": k == len(args.inputs) - 1, "sets": results}
            write_text_atomic(Path(args.json), json.dumps(doc, indent=1, allow_nan=False) + "\n")
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _add_spin_argument(parser) -> None:
    parser.add_argument(
        "--spin",
        choices=("none", "measured"),
        default="none",
        help="the tracker's spin prior per shot: the model's (none, default), or the set's measured spin "
        "(index.csv, the NPZ spin; shots without one: the model's)",
    )


def _cmd_export(args) -> int:
    """The frozen predictor: the Tracker's step with the model inside, for a program with JAX alone."""
    from ._run.export import export_predictor

    folder = export_predictor(_model(args.input), args.plane, args.out_dir, dtype=args.dtype)
    files = ", ".join(sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")))
    print(
        f"wrote {folder}: {files} ({args.dtype}); run it with examples/frozen_predictor.py {folder} CAPTURES"
    )
    return 0


def _add_export_parser(sub) -> None:
    exp = sub.add_parser(
        "export",
        formatter_class=DefaultsHelpFormatter,
        help="write the frozen predictor: the streaming step as files a program with JAX alone runs",
        description="Export the Tracker's step for MODEL and the plane (jax.export, and compiled for this "
        "machine) into DIR: a program with jax and numpy, without ppjax, loads and runs it "
        "(examples/frozen_predictor.py, docs/export.md).",
    )
    exp.add_argument("input", metavar="MODEL", help="model file (JSON), or the NPZ of a ppjax track run")
    exp.add_argument("--plane", type=_plane, required=True, help="hitting plane nx,ny,nz,d")
    exp.add_argument(
        "--dtype",
        choices=("float64", "float32"),
        default="float64",
        help="computation dtype",
    )
    exp.add_argument("--out", dest="out_dir", metavar="DIR", required=True, help="output folder (created)")
    exp.set_defaults(func=_cmd_export)


def _check_export(args) -> None:
    """`export`'s options beyond the common checks: a model file (not a folder), a plane, a writable folder."""
    if Path(args.input).is_dir():
        raise ValueError(f"{args.input}: a folder, not a model file")
    if not all(math.isfinite(v) for v in args.plane) or not any(args.plane[:3]):
        raise ValueError(
            f"--plane {','.join(map(str, args.plane))}: needs finite numbers and a nonzero normal"
        )
    _need_output(args.out_dir, "--out", folder=True)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="ppjax", description=__doc__)
    parser.add_argument("--version", action="version", version=f"ppjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser(
        "simulate",
        help="generate a synthetic set of shots with ground truth (NPZ)",
        formatter_class=DefaultsHelpFormatter,
    )
    sim.add_argument("--n", type=int, default=200, help="number of trajectories")
    sim.add_argument("--out", required=True, help="output NPZ")
    sim.add_argument("--seed", type=int, default=0, help="random seed")
    sim.add_argument("--rate-hz", type=float, default=200.0, help="camera rate [Hz]")
    sim.add_argument("--noise-m", type=float, default=0.002, help="position noise std per axis [m]")
    sim.add_argument("--spin-max", type=float, default=600.0, help="largest spin magnitude [rad/s]")
    sim.add_argument("--jitter-s", type=float, default=0.0, help="timestamp jitter std [s]")
    sim.add_argument("--drop-prob", type=float, default=0.0, help="probability that a capture is missing")
    sim.add_argument(
        "--outlier-prob", type=float, default=0.0, help="probability that a capture is an outlier"
    )
    sim.add_argument(
        "--params",
        metavar="MODEL",
        help="model file: the ball coefficients of the truth (default: the sourced defaults)",
    )
    sim.add_argument(
        "--plane", type=_plane, help="hitting plane nx,ny,nz,d (default: behind the far table end)"
    )
    sim.set_defaults(func=_cmd_simulate)

    trk = sub.add_parser(
        "track",
        help="run the tracker over a trajectory set and write its predictions (NPZ)",
        epilog=TRACK_OUTPUT,
        formatter_class=_RawEpilogDefaultsFormatter,
    )
    trk.add_argument("input", help="an NPZ set, a CSV, or a folder of CSVs")
    trk.add_argument("--out", required=True, help="output NPZ")
    trk.add_argument(
        "--params",
        metavar="MODEL",
        help='model file: JSON of BallParams and FilterConfig (its "filter" object), or the NPZ of an earlier '
        "ppjax track run (its model record)",
    )
    trk.add_argument("--plane", type=_plane, help="hitting plane nx,ny,nz,d (default: the set's own)")
    _add_spin_argument(trk)
    trk.add_argument(
        "--chunk",
        type=_positive_int,
        default=1024,
        help="trajectories per chunk: bounds the memory",
    )
    trk.set_defaults(func=_cmd_track)

    ev = sub.add_parser(
        "evaluate",
        help="Table I, error vs lead time, consistency, spin error",
        formatter_class=DefaultsHelpFormatter,
    )
    ev.add_argument("inputs", nargs="+", metavar="IN", help="NPZ sets, CSVs or CSV folders")
    ev.add_argument(
        "--params",
        metavar="MODEL",
        help='model file: BallParams (the table frame; the truth on synthetic sets), FilterConfig in "filter"; '
        "or the NPZ of a ppjax track run",
    )
    ev.add_argument(
        "--plane", type=_plane, help="hitting plane nx,ny,nz,d (default: the set's own, else the plane rule)"
    )
    _add_spin_argument(ev)
    ev.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR (matplotlib)")
    ev.add_argument(
        "--report", "--json", dest="json", metavar="JSON", help="write every number to this JSON file"
    )
    ev.add_argument("--baselines", default="poly,nospin,oracle", help="subset of poly,nospin,oracle")
    ev.add_argument("--chunk", type=_positive_int, default=1024, help="trajectories per track call")
    ev.add_argument("--rows", type=_count, default=11, help="Table I rows to print")
    ev.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ev.set_defaults(func=_cmd_evaluate)

    _add_export_parser(sub)
    _add_plugin_commands(sub)
    return parser


# Packages built on ppjax add commands here (`ppjax calibrate` comes from `ppjax.calibration`): each entry point
# names a function `register(subparsers)` that adds its subcommand (argparse only, so that `--help` stays fast)
# with `set_defaults(func=...)`. The library itself imports none of them.
COMMANDS_GROUP = "ppjax.commands"


def _add_plugin_commands(sub) -> None:
    from importlib.metadata import entry_points

    for entry in sorted(entry_points(group=COMMANDS_GROUP), key=lambda e: e.name):
        entry.load()(sub)


TRACK_OUTPUT = """output NPZ (N trajectories, T captures; load with numpy.load):
  names (N,) str              the input's trajectory names
  t (N, T), mask (N, T)       the input's capture times [s] and which captures exist
  state (N, T, 6)             filtered position [m] and velocity [m/s] after each capture
  spin (N, T, 3)              estimated spin [rad/s]
  hit_raw (N, T, 4)           the hitting point x, y, z [m], t [s] predicted from each capture alone
  hit (N, T, 4)               the fused hitting point; hit_cov (N, T, 4, 4) its covariance
  hit_valid (N, T)            where hit is valid
  status (N,) str             ok, too_short, no_crossing or diverged (status_code (N,): 0-3;
                              status_names: the names in code order)
  plane (N, 4)                the hitting plane used per trajectory, nx, ny, nz, d
  model ()                    the whole model used (ball and filter), as the model file's JSON text:
                              --params OUT.npz reads it back"""


# What bad input (arguments, files) can raise: a corrupt zip member surfaces as zlib.error, BadZipFile or
# EOFError from the standard library, without the file's name.
_CORRUPT_FILE_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError)


def _one_line(err: BaseException, args) -> str:
    text = " ".join(str(err).split("\n")) or type(err).__name__
    if isinstance(err, _CORRUPT_FILE_ERRORS):
        inputs = [args.input] if hasattr(args, "input") else list(getattr(args, "inputs", []))
        where = ", ".join(map(str, inputs)) or "input"
        text = f"{where}: corrupt or truncated file ({type(err).__name__}: {text})"
    return text


# ------------------------------------------------------------------------------------------------------------
# Before any work: every option checked, then JAX set up


def _need_matplotlib() -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display needed
        import matplotlib.pyplot  # noqa: F401
    except ImportError as err:
        raise ValueError(f"--plots needs matplotlib ({err}): pip install 'ppjax[plot]'") from None


def _need_input(path) -> None:
    if not Path(path).exists():
        raise ValueError(f"{path}: no such file or folder")


def _need_output(path, what: str, folder: bool = False) -> None:
    """An output path that can be written: its folder exists, and it is not a folder (or is one, `folder`)."""
    p = Path(path)
    if folder:
        if p.exists() and not p.is_dir():
            raise ValueError(f"{what} {path}: exists and is not a folder")
        parent = next((q for q in p.absolute().parents if q.exists()), None)
    else:
        if p.is_dir():
            raise ValueError(f"{what} {path}: is a folder, not a file")
        parent = p.absolute().parent
        if not parent.is_dir():
            raise ValueError(f"{what} {path}: the folder {parent} does not exist")
    if parent is not None and not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: the folder {parent} is not writable")


def check_options(args) -> None:
    """Every check that needs no computation: files to read exist, outputs can be written, optional packages
    are importable. Runs before JAX is imported, so a mistake costs nothing."""
    if args.command == "evaluate":
        _baselines(args.baselines)
    inputs = [args.input] if hasattr(args, "input") else list(getattr(args, "inputs", []))
    for path in inputs:
        _need_input(path)
    for option in ("params", "init"):
        if getattr(args, option, None):
            _need_input(getattr(args, option))
    for option in ("out", "json"):
        if getattr(args, option, None):
            _need_output(getattr(args, option), f"--{option}")
    if args.command == "evaluate" and args.plots:
        _need_output(args.plots, "--plots", folder=True)
        _need_matplotlib()
    if args.command == "export":
        _check_export(args)


def _start_jax() -> None:
    """Float64, and the persistent compilation cache unless `PPJAX_NO_CACHE` turns it off."""
    import jax

    from ._run.cache import cache_dir_from_env, enable_compilation_cache

    jax.config.update("jax_enable_x64", True)
    folder = cache_dir_from_env()
    if folder is not None:
        try:
            enable_compilation_cache(folder)
        except OSError as err:  # a read-only home: run without the cache rather than not at all
            print(f"ppjax: compilation cache off ({err}); set PPJAX_CACHE_DIR", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run one command; bad input: one line on stderr, exit status 2 (130 if interrupted), no traceback."""
    args = build_parser().parse_args(argv)
    try:
        check_options(args)
        _start_jax()
        return args.func(args)
    except KeyboardInterrupt:
        print(f"ppjax {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, *_CORRUPT_FILE_ERRORS) as err:
        print(f"ppjax {args.command}: error: {_one_line(err, args)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
