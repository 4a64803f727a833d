#!/usr/bin/env bash
# Every benchmark, in sequence, at the sizes of the README's Performance section; results in benchmarks/results/.
# Run from the repository root with the bench extra installed: pip install -e ".[bench]"
set -euo pipefail
cd "$(dirname "$0")"
python bench_ekf.py --n 10000 --length 200 --repeats 2 --filterpy-n 20
python bench_track.py --n 1000 --length 200 --repeats 2 --chunk 256 --sharded
python bench_tracker.py --captures 5000
python bench_compile_memory.py --n 10000 --n-track 1000 --chunk 256
python bench_accuracy.py --n 200
