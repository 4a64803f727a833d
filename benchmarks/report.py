"""The Markdown tables of benchmarks/results/*.json (what the README's Performance section shows).

python benchmarks/report.py            # all results
python benchmarks/report.py bench_ekf  # one
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import _common as C

TABLES = {
    "bench_ekf": (
        "results",
        [
            ("dtype", "dtype", ""),
            ("filter", "filter", ""),
            ("updates_per_s", "updates/s", ",.0f"),
            ("updates_per_cpu_s", "updates/CPU-s", ",.0f"),
            ("ppjax_speedup", "ppjax.ekf speed / row's", ".2f"),
            ("pos_rmse_mm", "pos. RMSE mm", ".2f"),
            ("flops_per_update", "flops/update", ",.0f"),
            ("fraction_of_peak", "of peak", ".1%"),
        ],
    ),
    "bench_track": (
        "results",
        [
            ("dtype", "dtype", ""),
            ("entry", "entry", ""),
            ("n", "N", ""),
            ("captures_per_s", "captures/s", ",.0f"),
            ("captures_per_cpu_s", "captures/CPU-s", ",.0f"),
            ("vs_first_row", "x first row", ".2f"),
        ],
    ),
    "bench_tracker": (
        "results",
        [
            ("dtype", "dtype", ""),
            ("dispatch", "dispatch", ""),
            ("what", "what", ""),
            ("median_us", "median us", ".0f"),
            ("p99_us", "p99 us", ".0f"),
            ("cpu_median_us", "CPU median us", ".0f"),
            ("cpu_p99_us", "CPU p99 us", ".0f"),
        ],
    ),
    "bench_compile_memory": (
        "compile",
        [
            ("entry", "entry point", ""),
            ("dtype", "dtype", ""),
            ("trace_s", "trace s", ".1f"),
            ("lower_s", "lower s", ".1f"),
            ("xla_compile_s", "XLA compile s", ".1f"),
            ("first_call_s", "first call s", ".1f"),
        ],
    ),
    "bench_compile_memory:memory": (
        "memory",
        [
            ("entry", "run", ""),
            ("dtype", "dtype", ""),
            ("n", "N", ""),
            ("chunk", "chunk", ""),
            ("rss_before_mib", "RSS before MiB", ".0f"),
            ("peak_rss_mib", "peak RSS MiB", ".0f"),
            ("result_mib", "result MiB", ".0f"),
        ],
    ),
    "bench_accuracy": (
        "results",
        [
            ("config", "config", ""),
            ("captures_per_s", "captures/s", ",.0f"),
            ("captures_per_cpu_s", "captures/CPU-s", ",.0f"),
            ("integ@0.2_pos_p90_mm", "integration err. p90 mm", ".3f"),
            ("integ@0.2_t_p90_ms", "p90 ms", ".3f"),
            ("integ_all_max_mm", "max mm", ".2f"),
            ("total@0.2_pos_med_mm", "total err. median mm", ".1f"),
            ("total@0.2_pos_p90_mm", "p90 mm", ".1f"),
            ("std_err_med", "c_h std err. median", ".1%"),
            ("std_err_p90", "p90", ".1%"),
            ("nees_med", "NEES median", ".2f"),
        ],
    ),
}


def main():
    wanted = sys.argv[1:]
    for key, (field, cols) in TABLES.items():
        name = key.split(":")[0]
        if wanted and name not in wanted:
            continue
        for path in sorted(C.RESULTS.glob(f"{name}*.json")):
            data = json.loads(Path(path).read_text())
            if field not in data or not data[field]:
                continue
            m = data.get("machine", {})
            print(f"\n### {path.stem} ({field})\n")
            where = f"{m.get('cores')} cores, {m.get('cpu')}, load {m.get('load_average')}"
            print(f"`{data.get('command', '')}` ({where})\n")
            print(C.table(data[field], cols))


if __name__ == "__main__":
    main()
