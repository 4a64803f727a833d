"""The Markdown tables of benchmarks/results/*.json, for benchmarks/README.md.

    python benchmarks/report.py              # print every table
    python benchmarks/report.py bench_ekf    # one benchmark's tables
    python benchmarks/report.py --write      # rewrite the tables section of benchmarks/README.md

`--write` replaces what lies between the `<!-- tables:start -->` and `<!-- tables:end -->` markers of
benchmarks/README.md, so that a rerun of a benchmark followed by `--write` keeps the README's numbers those of
the latest run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import _common as C

README = C.HERE / "README.md"
START, END = "<!-- tables:start -->", "<!-- tables:end -->"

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
            ("model", "model", ""),
            ("tree", "tree", ""),
            ("what", "what", ""),
            ("median_us", "median us", ",.0f"),
            ("p99_us", "p99 us", ",.0f"),
            ("max_us", "max us", ",.0f"),
            ("cpu_median_us", "CPU median us", ",.0f"),
            ("cpu_p99_us", "CPU p99 us", ",.0f"),
            ("median_vs_baseline", "median new/base", ".2f"),
            ("p99_vs_baseline", "p99 new/base", ".2f"),
        ],
    ),
    "bench_tracker:startup": (
        "startup",
        [
            ("model", "model", ""),
            ("tree", "tree", ""),
            ("cache", "cache", ""),
            ("first_prediction_s", "first prediction s", ".2f"),
            ("first_prediction_cpu_s", "CPU s", ".2f"),
            ("peak_rss_mib", "peak RSS MiB", ".0f"),
            ("rss_mib", "RSS after MiB", ".0f"),
            ("first_prediction_vs_baseline", "time new/base", ".2f"),
            ("peak_rss_vs_baseline", "peak RSS new/base", ".2f"),
        ],
    ),
    "bench_tracker:frozen": (
        "frozen",
        [
            ("case", "case", ""),
            ("first_s", "first prediction s", ".2f"),
            ("first_cpu_s", "CPU s", ".2f"),
            ("rss_first_mb", "peak RSS MB", ".0f"),
            ("rss_trimmed_mb", "RSS trimmed MB", ".0f"),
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


TITLES = {
    "bench_ekf": "1. Part A, batched: measurement updates per second",
    "bench_track": "2. The whole algorithm: captures per second",
    "bench_tracker": "3. Streaming: `Tracker.update` latency per capture",
    "bench_tracker:startup": "3. Streaming: a new process's first prediction (after `import jax`) and memory",
    "bench_tracker:frozen": "3. Streaming: the frozen predictor's first prediction and memory (bench_frozen.py)",
    "bench_compile_memory": "4. Compile time (first call, fresh process)",
    "bench_compile_memory:memory": "4. Peak memory",
    "bench_accuracy": "5. The cost of accuracy (errors 0.2 s before the crossing)",
    "yardstick": "6. Accuracy against a batch fit (median hitting-point error)",
}
YARDSTICK_ROWS = (
    ("batch_fit", "batch fit"),
    ("state_fused", "9-D fused"),
    ("state_unfiltered", "9-D unfiltered"),
    ("rls_fused", "RLS fused"),
    ("rls_unfiltered", "RLS unfiltered"),
)


def _files(name: str) -> list[Path]:
    """`results/NAME.json` and `results/NAME_*.json` (not `bench_tracker.json` for `bench_track`)."""
    return sorted(
        p for p in C.RESULTS.glob(f"{name}*.json") if p.stem == name or p.stem.startswith(name + "_")
    )


def _where(data: dict) -> str:
    m = data.get("machine", {})
    load = m.get("load_average")
    parts = [
        f"{m.get('cores')} cores",
        str(m.get("cpu")),
        f"jax {m.get('jax')}",
        f"backend {m.get('backend')}",
    ]
    if load:
        parts.append(f"load {load[0]:.1f}")
    return ", ".join(parts)


def _command(data: dict) -> str:
    """The command as a user runs it from the repository root (the JSON records it as run in benchmarks/)."""
    words = data.get("command", "").split()
    # `--out PATH` only said where the JSON went; the file read here is where it lives now.
    while "--out" in words:
        i = words.index("--out")
        del words[i : i + 2]
    cmd = " ".join(words)
    if cmd.startswith("python ") and not cmd.startswith("python benchmarks/"):
        cmd = "python benchmarks/" + cmd[len("python ") :]
    return cmd


def _yardstick_command(data: dict) -> str:
    noise = data.get("noise", {})
    cmd = f"python benchmarks/yardstick.py --n {data.get('n')} --seed {data.get('seed')}"
    if "accel_std" in noise:
        cmd += f" --accel-std {noise['accel_std']:g}"
    if "rebound_vel_std" in noise:
        cmd += f" --rebound-std {noise['rebound_vel_std']:g} {noise['rebound_spin_std']:g}"
    if "fusion_forget" in noise:
        cmd += f" --forget {noise['fusion_forget']:g}"
    return cmd


def yardstick_table(data: dict) -> str:
    """Rows: estimators; columns: lead times; cells: median position error [mm] / time error [ms]."""
    leads = [str(x) for x in data.get("leads_s", (0.1, 0.2, 0.3))]
    rows = []
    for key, label in YARDSTICK_ROWS:
        row = {"estimator": label}
        for lead in leads:
            pos, tm = data[lead][key]
            base = data[lead]["batch_fit"][0]
            row[lead] = f"{1e3 * pos:.2f} mm, {1e3 * tm:.2f} ms ({pos / base:.2f}x)"
        rows.append(row)
    return C.table(rows, [("estimator", "estimator", "")] + [(lead, f"{lead} s ahead", "") for lead in leads])


def sections(wanted=()) -> list[str]:
    """One Markdown block per results file and table: a heading, the command and machine, the table."""
    out = []
    for key, (field, cols) in TABLES.items():
        name = key.split(":")[0]
        if wanted and name not in wanted:
            continue
        for path in _files(name):
            data = json.loads(path.read_text())
            if field not in data or not data[field]:
                continue
            title = TITLES[key] + ("" if path.stem == name else f" ({path.stem[len(name) + 1 :]})")
            out.append(f"### {title}\n\n`{_command(data)}` ({_where(data)})\n\n{C.table(data[field], cols)}")
    if not wanted or "yardstick" in wanted:
        for path in _files("yardstick"):
            data = json.loads(path.read_text())
            variant = path.stem[len("yardstick_") :] or "default"
            out.append(
                f"### {TITLES['yardstick']} ({variant})\n\n`{_yardstick_command(data)}` "
                f"({data.get('n')} synthetic shots, 200 Hz, 2 mm noise, true coefficients)\n\n"
                f"{yardstick_table(data)}"
            )
    return out


def write_readme(blocks: list[str], readme: Path = README) -> None:
    text = readme.read_text(encoding="utf-8")
    if START not in text or END not in text:
        raise SystemExit(f"{readme}: no {START} ... {END} markers to write between")
    before, rest = text.split(START, 1)
    _, after = rest.split(END, 1)
    note = (
        "<!-- written by `python benchmarks/report.py --write` from results/*.json: do not edit by hand -->"
    )
    body = "\n\n".join([note, *blocks])
    readme.write_text(f"{before}{START}\n{body}\n{END}{after}", encoding="utf-8")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    write = "--write" in argv
    wanted = [a for a in argv if a != "--write"]
    blocks = sections(wanted)
    if write:
        if wanted:
            raise SystemExit("--write rewrites every table: give no benchmark names with it")
        write_readme(blocks)
        print(f"wrote {len(blocks)} tables into {README}")
    else:
        print("\n\n".join(blocks))


if __name__ == "__main__":
    main()
