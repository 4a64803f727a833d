"""Where the rebound's velocity coefficients come from: their recovery on eq. 5 shots under `bounces="auto"`,
the default (the trajectory fit's coefficients; the contact height, the rebound's model error and the
coefficients it left alone measured on the bounces, then the learned rebound), and under `bounces="refit"`
(every velocity coefficient refitted bounce by bounce, from the filter's state before each).

The slow test's set: 200 simulated shots, the true spin known, 160 fitted from the defaults; the relative error
of each coefficient against the truth. Held out on the recorded sets, the two (and the learned rebound) are
compared by `learned_rebound.py`.

    python benchmarks/bounce_coefficients.py
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the command line's precision; this script is an application

import ppjax  # noqa: E402
from benchmarks import _common  # noqa: E402
from benchmarks.ablation import _timed  # noqa: E402
from ppjax import calibration  # noqa: E402

VARIANTS = ("auto", "refit")


# The slow test's truth (tests/test_calibration.py), fitted from the defaults.
TRUTH = dict(k_d=0.14, k_m=1.1e-3, e_z=0.92, a1=0.65, a2=0.55, a3=0.0095, a4=-0.007)


def synthetic(args, say) -> dict:
    data = ppjax.simulate(200, params=ppjax.BallParams(rebound="linear", **TRUTH), seed=21, noise_m=0.001)
    out = {"truth": TRUTH, "n_simulated": 200, "holdout": 0.2}
    for v in VARIANTS:
        res, seconds = _timed(
            calibration.fit, data, init=ppjax.BallParams(rebound="linear"), holdout=0.2, bounces=v
        )
        err = {k: float(getattr(res.params, k)) / t - 1 for k, t in TRUTH.items()}
        out[v] = {"seconds": seconds, "relative_error": err, "free": res.settings["free"]}
        say(f"{v}: {seconds:.0f} s; " + ", ".join(f"{k} {100 * e:+.1f}%" for k, e in err.items()))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", default=str(ROOT / "benchmarks" / "results" / "bounce_coefficients_synthetic.json")
    )
    args = parser.parse_args(argv)
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    ppjax.enable_compilation_cache()
    tic = time.perf_counter()
    out = synthetic(args, say)
    meta = dict(command=" ".join(["benchmarks/bounce_coefficients.py"] + sys.argv[1:]))
    meta.update(elapsed_s=time.perf_counter() - tic, machine=_common.machine())
    Path(args.out).write_text(json.dumps(ppjax.json_ready(dict(out, meta=meta)), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
