"""What the Tracker's compiled step is made of, and what loading it costs a new process.

For the default model and the calibrated four-mode MPI model (`data/params_mpi.json`), float64: the step as
`ppjax.Tracker` compiles it (`tracker._compile_tracker_step`), its HLO instructions after XLA's optimisation (as
the stored program holds them, fused computations included) by the part of the algorithm that made them (from
the instructions' stack frames; an instruction without a frame, such as a fused computation's parameter,
counts for the instruction that calls its computation), its computations, its serialized size, and what
`deserialize_and_load` of it costs a fresh process with JAX (what a warm start does): wall and CPU time, and
the rise of the peak resident memory (`VmHWM`), the median of `--rounds` processes. With `--baseline TREE` (a
source tree holding ppjax/, e.g. a git worktree of an earlier commit) that tree's step is measured the same
way, in processes of its own.

    python tools/step_size.py                                  # this checkout
    python tools/step_size.py --baseline /tmp/before --rounds 5
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pickle
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TREE = Path(sys.argv[sys.argv.index("--tree") + 1]).resolve() if "--tree" in sys.argv else ROOT
sys.path.insert(0, str(TREE))
sys.path.insert(1, str(ROOT / "benchmarks"))
import _common as C  # noqa: E402

jax = C.setup_jax(x64=True)
jax.config.update("jax_cpu_enable_async_dispatch", False)

import ppjax  # noqa: E402
from ppjax._run import tracker as _tracker_mod  # noqa: E402

MODELS = {"default": None, "mpi": ROOT / "data" / "params_mpi.json"}
PLANE = np.array([1.0, 0.0, 0.0, 2.0])

# The parts, each by the ppjax functions whose instructions it holds (the first that matches, in this order).
PARTS = [
    ("B: covariance sweep", ("_hit_covariance",)),
    ("B: search and Newton", ("_hit_ahead.<locals>.", "solve_event_time")),  # within _hit_ahead only
    (
        "B: the rest of Part B",
        ("_hit_ahead", "predict_hit", "widen_sidespin_prior", "_raw_hit.<locals>.predict"),
    ),
    ("A: propagation and Jacobians", ("predict",)),
    ("A: measurement update", ("update",)),
    ("spin RLS", ("rls_update",)),
    ("LS initialisation", ("initial_state",)),
    ("fusion and reported covariances", ("fuse", "_fuse_step", "_reported_cov")),
    ("mixture over spin modes", ("_moments", "_mixture_step")),
]


def _part(chain: list[str]) -> str:
    names = set(chain)
    for part, functions in PARTS:
        for f in functions:
            if part == "B: search and Newton":
                if "_hit_ahead" in names and any(n.startswith(f) or n == f for n in names):
                    return part
            elif part == "mixture over spin modes" and f == "_mixture_step":
                if f in names and "_mixture_step.<locals>.one_mode" not in names:
                    return part
            elif f in names:
                return part
    return "bookkeeping (restarts, buffers, outputs, packing)"


def _frames(text: str) -> dict:
    """Stack frame id -> (function name, parent frame id) from an HLO module's text."""
    sec, names, locs, parent = None, {}, {}, {}
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            sec = line
        elif sec == "FunctionNames" and (m := re.match(r'(\d+) "(.*)"', line)):
            names[int(m[1])] = m[2]
        elif sec == "FileLocations" and (
            m := re.match(r"(\d+) \{file_name_id=\d+ function_name_id=(\d+)", line)
        ):
            locs[int(m[1])] = names[int(m[2])]
        elif sec == "StackFrames" and (
            m := re.match(r"(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)", line)
        ):
            parent[int(m[1])] = (locs[int(m[2])], int(m[3]) - 1)
    return parent


def instructions_by_part(text: str) -> tuple[int, int, dict]:
    """(instructions, computations, {part: instructions}) of an HLO module's text."""
    parent = _frames(text)
    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(ENTRY )?%([\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            cur = comps.setdefault(m[2], [])
            continue
        if cur is None or not re.match(r"\s+(ROOT )?%[\w.\-]+ = ", line):
            continue
        f = re.search(r"stack_frame_id=(\d+)", line)
        frame, seen, chain = int(f[1]) if f else 0, set(), []
        while frame in parent and frame not in seen:
            seen.add(frame)
            name, frame = parent[frame]
            chain.append(name)
        called = re.findall(
            r"(?:calls|body|condition|to_apply|branch_computations)=\{?([%\w.\-, ]+)\}?", line
        )
        callees = [c.strip().lstrip("%") for group in called for c in group.split(",")]
        cur.append((_part(chain) if chain else None, callees))
    inherited, changed = {}, True
    while changed:  # a computation's unattributed instructions count for the instruction that calls it
        changed = False
        for name, rows in comps.items():
            for part, callees in rows:
                part = part or inherited.get(name)
                for c in callees:
                    if part and c in comps and c not in inherited:
                        inherited[c], changed = part, True
    parts = collections.Counter()
    for name, rows in comps.items():
        for part, _ in rows:
            parts[part or inherited.get(name, "unattributed")] += 1
    return sum(parts.values()), len(comps), dict(parts.most_common())


_LOAD = r"""
import pickle, resource, sys, time
import jax
jax.config.update("jax_enable_x64", True)
from jax.experimental.serialize_executable import deserialize_and_load
sys.path.insert(0, sys.argv[2])
import ppjax._run.tracker  # the stored trees name its types
jax.devices()
hwm = lambda: int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) / 1024
cpu = lambda: sum(resource.getrusage(resource.RUSAGE_SELF)[:2])
blob = pickle.loads(open(sys.argv[1], "rb").read())
h0, c0, t0 = hwm(), cpu(), time.perf_counter()
deserialize_and_load(*blob)
print(time.perf_counter() - t0, cpu() - c0, hwm() - h0, hwm())
"""


def measure(rounds: int) -> list[dict]:
    from jax.experimental.serialize_executable import serialize

    rows = []
    for name, path in MODELS.items():
        model = ppjax.load_model(path) if path else ppjax.Model()
        # The model as a Tracker holds it (on the host, in float64), and the step it compiles.
        host = [_tracker_mod._on_host(m, np.float64) for m in (model.params, model.config)]
        fns = _tracker_mod._flat_tracker_fns((*host, PLANE, np.zeros(3)), np.float64)
        vec = lambda n: jax.ShapeDtypeStruct((n,), np.float64)  # noqa: E731
        compiled = jax.jit(fns.step).lower(vec(fns.model.size), vec(fns.carry.size), vec(5)).compile()
        total, n_comps, parts = instructions_by_part(compiled.as_text())
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "step.pkl"
            path.write_bytes(pickle.dumps(serialize(compiled)))
            size = path.stat().st_size
            loads = [
                [float(v) for v in subprocess.run(
                    [sys.executable, "-c", _LOAD, str(path), str(TREE)], capture_output=True, text=True, check=True
                ).stdout.split()]
                for _ in range(rounds)
            ]  # fmt: skip
        wall, cpu, rise, peak = np.median(np.asarray(loads), axis=0)
        rows.append(
            {
                "model": name,
                "instructions": total,
                "computations": n_comps,
                "serialized_mb": size / 1e6,
                "load_s": float(wall),
                "load_cpu_s": float(cpu),
                "load_peak_rise_mib": float(rise),
                "peak_after_load_mib": float(peak),
                "parts": parts,
            }
        )
        print(f"{TREE.name} {name}: {total} instructions, {n_comps} computations, {size / 1e6:.2f} MB, load "
              f"{wall:.2f} s ({cpu:.2f} s CPU), peak +{rise:.0f} MiB", flush=True)  # fmt: skip
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3, help="fresh processes per load")
    ap.add_argument("--baseline", help="a source tree holding ppjax/ to measure too")
    ap.add_argument("--tree", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(C.RESULTS / "step_size.json"))
    args = ap.parse_args()
    before = os.getloadavg()
    payload = {"machine": C.machine(), "tree": str(TREE)}
    if args.baseline:  # first, in a process of its own
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "baseline.json"
            cmd = [sys.executable, __file__, "--tree", args.baseline, "--out", str(out)]
            subprocess.run([*cmd, "--rounds", str(args.rounds)], check=True)
            payload["baseline"] = json.loads(out.read_text())["current"]
    payload["current"] = measure(args.rounds)
    payload["load_average"] = {"before": before, "after": os.getloadavg()}
    print("wrote", C.write_json("step_size", payload, args.out))


if __name__ == "__main__":
    main()
