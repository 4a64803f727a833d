"""The three `ppjax evaluate` runs of docs/evaluation.md, each report kept as a results JSON.

    python benchmarks/evaluate_sets.py --data DIR     # DIR: spindoe/ and mpi_ball_prediction/ (see README)

Runs, as a user would at the repository root (the recorded sets are left out without `--data`):

    ppjax evaluate data/synthetic_200hz.npz --report ...
    ppjax evaluate DIR/spindoe/trajectories --params data/frame_spindoe.json --report ...
    ppjax evaluate DIR/mpi_ball_prediction --params data/frame_mpi.json --plane 1,0,0,2.0 --report ...

and writes each report (every number `ppjax evaluate` prints) with the command and the machine into
`benchmarks/results/evaluate_{synthetic,spindoe,mpi}.json`; `python benchmarks/report.py --write` renders the
tables of docs/evaluation.md from them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import _common as C

ROOT = C.HERE.parent


def runs(data: Path | None) -> dict[str, list[str]]:
    out = {"synthetic": ["data/synthetic_200hz.npz"]}
    if data is not None:
        out["spindoe"] = [str(data / "spindoe" / "trajectories"), "--params", "data/frame_spindoe.json"]
        out["mpi"] = [
            str(data / "mpi_ball_prediction"),
            "--params",
            "data/frame_mpi.json",
            "--plane",
            "1,0,0,2.0",
        ]
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=os.environ.get("PPJAX_DATA"), help="the recorded sets")
    args = parser.parse_args(argv)
    ppjax_cli = Path(sys.executable).with_name("ppjax")
    for name, cli_args in runs(args.data).items():
        with tempfile.TemporaryDirectory() as tmp:
            report = Path(tmp) / "report.json"
            command = ["ppjax", "evaluate", *cli_args]
            subprocess.run(
                [str(ppjax_cli), *command[1:], "--report", str(report), "--quiet"], cwd=ROOT, check=True
            )
            payload = json.loads(report.read_text())
        shown = " ".join(command).replace(str(args.data), "DIR") if args.data else " ".join(command)
        path = C.RESULTS / f"evaluate_{name}.json"
        path.write_text(json.dumps({"command": shown, "machine": C.machine(), **payload}, indent=1) + "\n")
        print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
