"""The Markdown tables of benchmarks/results/*.json, for benchmarks/README.md, README.md and docs/*.md.

    python benchmarks/report.py              # print every table of benchmarks/README.md
    python benchmarks/report.py bench_ekf    # one benchmark's tables
    python benchmarks/report.py --block lead # one generated block of the documents
    python benchmarks/report.py --write      # rewrite every generated part of the documents

`--write` replaces what lies between the `<!-- tables:start -->` and `<!-- tables:end -->` markers of
benchmarks/README.md, and every block `<!-- results:NAME -->` ... `<!-- /results -->` of README.md, docs/*.md
and benchmarks/README.md by what `BLOCKS[NAME]` renders from the JSON, so that a rerun of a benchmark followed
by `--write` keeps the documents' numbers those of the latest run. tests/test_documented_numbers.py fails on a
block that differs from its rendering, and on a number in the prose that no results JSON holds.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import _common as C

README = C.HERE / "README.md"
START, END = "<!-- tables:start -->", "<!-- tables:end -->"
ROOT = C.HERE.parent
# A generated block: its opening marker names the renderer; the text up to the closing marker is its output.
BLOCK = re.compile(r"<!-- results:([\w.-]+) -->\n(.*?)<!-- /results -->", re.S)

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


# ------------------------------------------------------------------------------------------------------------
# Generated blocks of README.md and docs/*.md: `<!-- results:NAME -->` ... `<!-- /results -->`


def documents() -> list[Path]:
    """The documents whose generated blocks `--write` rewrites and the test checks."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), README]


def _load(stem: str) -> dict:
    return json.loads((C.RESULTS / f"{stem}.json").read_text())


def _row(rows: list[dict], **where) -> dict:
    """The one row of `rows` with these values; an error naming them where there is none or several."""
    found = [r for r in rows if all(r.get(k) == v for k, v in where.items())]
    if len(found) != 1:
        raise KeyError(f"{len(found)} rows with {where}")
    return found[0]


def _set(stem: str, name: str) -> dict:
    return next(s for s in _load(stem)["sets"] if s["name"] == name)


def _lead(lead: float) -> str:
    return f"{lead:g} s"


def _cm(x: float) -> str:
    return f"{100 * x:.2f}"


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = [("| " + " | ".join(header) + " |").replace("|  |", "| |"), "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


CALIBRATED = "fitted speed, fitted fusion fused"  # what `calibration fit` writes: real_data.py's main column


def lead_summary() -> str:
    """README: held-out median error [cm] per lead, defaults fused / unfiltered, calibrated, the polynomial."""
    sets = [_set("real_data", "spindoe"), _set("real_data", "mpi")]
    header = ["lead"]
    for label, _ in zip(("SpinDOE", "MPI"), sets):
        header += [f"{label}: defaults fused / unfiltered", "calibrated", "polynomial"]
    rows = []
    for i, lead in enumerate(sets[0]["lead_times"]):
        row = [_lead(lead)]
        for s in sets:
            c = s["columns"]
            med = {k: c[k]["pos_median"][i] for k in ("defaults fused", "defaults unfiltered", CALIBRATED)}
            row += [
                f"{_cm(med['defaults fused'])} / {_cm(med['defaults unfiltered'])}",
                _cm(med[CALIBRATED]),
                _cm(c["polynomial"]["pos_median"][i]),
            ]
        rows.append(row)
    return _md(header, rows)


HELD_OUT_COLUMNS = (
    ("polynomial", "polynomial"),
    ("fitted eq. 5 unfiltered", "eq. 5"),
    ("fitted speed unfiltered", "speed"),
    ("fitted friction unfiltered", "friction"),
    (CALIBRATED, "calibrated"),
)


def held_out(name: str) -> str:
    """docs/evaluation.md: one recorded set's held-out median error [cm], every column of real_data.py."""
    s = _set("real_data", name)
    c = s["columns"]
    header = ["lead", "n", "defaults fused / unfiltered"] + [label for _, label in HELD_OUT_COLUMNS]
    rows = []
    for i, lead in enumerate(s["lead_times"]):
        row = [_lead(lead), str(c["defaults fused"]["n"][i])]
        row.append(
            f"{_cm(c['defaults fused']['pos_median'][i])} / {_cm(c['defaults unfiltered']['pos_median'][i])}"
        )
        row += [_cm(c[key]["pos_median"][i]) for key, _ in HELD_OUT_COLUMNS]
        rows.append(row)
    return _md(header, rows)


def held_out_table1() -> str:
    """docs/evaluation.md: Table I over the held-out trajectories and the hit NEES inside its 95% band."""
    sets = {"spindoe": ("x", "z"), "mpi": ("y", "z")}
    rows = []
    for key, label in (
        ("defaults fused", "defaults fused"),
        ("defaults unfiltered", "defaults unfiltered"),
        (CALIBRATED, "calibrated"),
    ):
        row = [label]
        for name, axes in sets.items():
            col = _set("real_data", name)["columns"][key]
            std = col["table1_mean_std"]
            row += [
                " / ".join(_cm(std[a]) for a in axes) + f" / {1e3 * std['t']:.1f}",
                f"{col['hit_nees_inside']:.3f}",
            ]
        rows.append(row)
    return _md(["", "SpinDOE", "NEES", "MPI", "NEES"], rows)


def _sig3(x: float) -> str:
    """Three significant figures, as the yardstick's tables print millimetres."""
    return f"{x:.3g}" if abs(x) >= 100 else f"{x:.{max(0, 2 - int(f'{abs(x):e}'.split('e')[1]))}f}"


def yardstick_summary() -> str:
    """docs/evaluation.md: the batch fit against the tracker, matched noise levels, median error [mm]."""
    data = _load("yardstick_matched_noise_forget09")
    keys = ("batch_fit", "state_fused", "state_unfiltered", "rls_fused", "rls_unfiltered")
    header = ["lead", "batch fit", "fused", "unfiltered", "RLS spin, fused", "RLS spin, unfiltered"]
    rows = [
        [_lead(float(lead))] + [f"{_sig3(1e3 * data[lead][k][0])} mm" for k in keys]
        for lead in (str(x) for x in data["leads_s"])
    ]
    return _md(header, rows)


def _tracker(rows, dtype, model, tree="new", what="Tracker.update, gc off", dispatch="inline"):
    return _row(rows, dtype=dtype, model=model, tree=tree, what=what, dispatch=dispatch)


def _us(r: dict) -> str:
    return f"{r['median_us']:.0f} / {r['p99_us']:.0f}"


def speed_summary() -> str:
    """README: the throughput and latency table and a new process's start-up, from the bench_* JSON."""
    ekf, track, tracker = _load("bench_ekf"), _load("bench_track"), _load("bench_tracker")
    col = {}
    for dtype in ("float64", "float32"):
        er = ekf["results"]
        own = _row(er, dtype=dtype, filter="ppjax.ekf")
        tr = track["results"]
        lat = tracker["results"]
        col[dtype] = [
            f"{own['updates_per_s']:,.0f} updates/s",
            f"{_row(tr, dtype=dtype, entry='ppjax.track')['captures_per_s']:,.0f} captures/s",
            f"{_row(tr, dtype=dtype, entry='sharded_track (2 devices)')['captures_per_s']:,.0f} captures/s",
            f"{_us(_tracker(lat, dtype, 'default'))} µs; MPI{' model' * (dtype == 'float64')} "
            f"{_us(_tracker(lat, dtype, 'mpi'))}",
        ]
    dyn = _row(ekf["results"], dtype="float64", filter="dynamax EKF (vmap)")["ppjax_speedup"]
    fpy = next(r for r in ekf["results"] if r["dtype"].startswith("float64") and "filterpy" in r["filter"])
    col["float64"][0] += f" ({dyn:.2f}× dynamax, {fpy['ppjax_speedup']:.0f}× filterpy)"
    own = _row(ekf["results"], dtype="float64", filter="ppjax.ekf")
    track_n = _row(track["results"], dtype="float64", entry="ppjax.track")
    cpu = tracker["machine"]["cpu"]
    where = "" if cpu == ekf["machine"]["cpu"] else f" ({cpu} run)"
    labels = [
        f"`ppjax.ekf` (Part A, {own['n']:,} × {own['length']} captures)",
        f"`ppjax.track` (everything, {track_n['n']:,} × {track_n['length']})",
        "`ppjax.sharded_track`, 2 CPU devices",
        f"`Tracker.update`, inline dispatch, median / p99{where}",
    ]
    table = _md(
        ["", "float64", "float32"], [[a, b, c] for a, b, c in zip(labels, col["float64"], col["float32"])]
    )
    warm = [_row(tracker["startup"], tree="new", model=m, cache="warm") for m in ("default", "mpi")]
    frozen = _row(tracker["frozen"], case="compiled", dtype="float64")
    first = _span([r["first_prediction_s"] for r in warm], ".2f")
    peak = _span([r["peak_rss_mib"] for r in warm], ".0f")
    return (
        f"{table}\n\nA new process's first prediction, cache warm, {first} s after `import jax`, {peak} MiB at the "
        f"peak (frozen:\n{frozen['first_s']:.2f} s, {frozen['rss_first_mb']:.0f} MB)."
    )


def _span(values: list[float], fmt: str) -> str:
    lo, hi = (format(v, fmt) for v in (min(values), max(values)))
    return lo if lo == hi else f"{lo}-{hi}"


def tracker_latency() -> str:
    """docs/performance.md: float64, inline dispatch, median / p99 [µs], the baseline and the current code."""
    rows = _load("bench_tracker")["results"]
    whats = (
        "Tracker.update, gc off",
        "jitted step alone (device inputs)",
        "jitted step alone, best of 3 per capture",
    )
    out = []
    for model, label in (("default", "default"), ("mpi", "MPI, four modes")):
        for tree, code in (("baseline", "baseline"), ("new", "current")):
            out.append([label, code] + [_us(_tracker(rows, "float64", model, tree, w)) for w in whats])
    header = ["model", "code", "`update`", "step alone", "step alone, each capture's best of 3"]
    return _md(header, out)


EVALUATE_AXES = {"synthetic": ("y", "z"), "spindoe": ("x", "z"), "mpi": ("y", "z")}
EVALUATE_LEADS = {
    "synthetic": (0.05, 0.1, 0.2, 0.3, 0.5),
    "spindoe": (0.05, 0.1, 0.2, 0.3),
    "mpi": (0.05, 0.1, 0.2, 0.3, 0.5),
}
EVALUATE_METHODS = (
    ("fused", "ppjax fused"),
    ("unfiltered", "ppjax unfiltered"),
    ("polynomial", "polynomial"),
    ("ekf_no_spin", "EKF without spin"),
    ("oracle", "oracle"),
)


def evaluate_table1(name: str) -> str:
    """docs/evaluation.md: Table I of one `ppjax evaluate` run, the two axes across the plane and the time."""
    t1 = _load(f"evaluate_{name}")["sets"][0]["table1"]
    header = ["std of the prediction"]
    for a in (*EVALUATE_AXES[name], "t"):
        header += [f"{a} unfiltered", f"{a} fused"]
    rows = []
    labels = [("mean over the trajectories", t1["mean"]), ("median", t1["median"])]
    if t1["after_bounce"]["n_captures"] and name != "mpi":
        labels.append(("mean, captures after the bounce only", t1["after_bounce"]["mean"]))
    for label, stats in labels:
        row = [label]
        for a in (*EVALUATE_AXES[name], "t"):
            unit = "ms" if a == "t" else "mm"
            row += [f"{1e3 * stats[k][a]:.1f} {unit}" for k in ("unfiltered", "fused")]
        rows.append(row)
    return _md(header, rows)


def evaluate_leads(name: str) -> str:
    """docs/evaluation.md: median / p90 position error [mm] per lead of one `ppjax evaluate` run."""
    lt = _load(f"evaluate_{name}")["sets"][0]["lead_time"]
    methods = [(k, label) for k, label in EVALUATE_METHODS if k in lt["methods"]]
    rows = []
    for lead in EVALUATE_LEADS[name]:
        i = next(j for j, x in enumerate(lt["lead_times"]) if abs(x - lead) < 1e-9)
        row = [f"{lead:.2f} s", str(lt["n_common"][i])]
        for k, _ in methods:
            m = lt["methods"][k]
            row.append(f"{1e3 * m['pos_median'][i]:.1f} / {1e3 * m['pos_p90'][i]:.1f}")
        rows.append(row)
    return _md(["lead", "n"] + [label for _, label in methods], rows)


SET_LABELS = {"spindoe": "SpinDOE", "mpi": "MPI"}


def ablation(stem: str) -> str:
    """docs/calibration.md: per recorded set, the held-out median fused error [cm] per lead of the full
    calibration, each step off and all off (benchmarks/ablation.py), the fused hit NEES inside its 95% band and
    the seconds per fold's calibration."""
    data = _load(stem)
    out = []
    for s in data["sets"]:
        cols = s["columns"]
        rows = [
            [_lead(lead), str(cols["full"]["n"][i])] + [_cm(cols[c]["pos_median"][i]) for c in cols]
            for i, lead in enumerate(s["lead_times"])
        ]
        rows.append(["NEES in band", ""] + [f"{cols[c]['hit_nees_inside']:.0%}" for c in cols])
        seconds = [sum(f[c]["seconds"] for f in s["per_fold"]) / len(s["per_fold"]) for c in cols]
        rows.append(["s per fold", ""] + [f"{x:.0f}" for x in seconds])
        fitted = "/".join(str(f["n_train"]) for f in s["per_fold"])
        out.append(
            f"{SET_LABELS[s['name']]}, {s['n_trajectories']} trajectories, {s['folds']} folds (each calibrated "
            f"on {fitted}):\n\n" + _md(["lead", "n", *cols], rows)
        )
    timing = data.get("calibrate_timing")
    if timing:
        out.append(
            f"`ppjax calibrate` with its defaults on {timing['n']} SpinDOE trajectories: {timing['seconds']:.0f} s "
            f"({timing['machine']['cores']} cores, load {timing['machine']['load_average'][0]:.1f})."
        )
    return "\n\n".join(out)


def _ablation_rows(stem: str, names: dict) -> list[list[str]]:
    """`ablation_summary`'s rows of one run: per variant (`names`: column -> label), per set the medians per
    lead joined by "/", the NEES inside its band and the mean seconds of a fold's calibration."""
    sets = _load(stem)["sets"]
    rows = []
    for col, label in names.items():
        row = [label]
        for s in sets:
            c = s["columns"][col]
            seconds = sum(f[col]["seconds"] for f in s["per_fold"]) / len(s["per_fold"])
            row += [
                "/".join(_cm(x) for x in c["pos_median"]),
                f"{c['hit_nees_inside']:.0%}",
                f"{seconds:.0f}",
            ]
        rows.append(row)
    return rows


def ablation_summary() -> str:
    """docs/calibration.md: the calibration's steps held out on both recorded sets (benchmarks/ablation.py):
    this code's steps each off in turn (ablation.json), and the step that went, against the full calibration
    that still had it (ablation_removed.json)."""
    now = {c: c for c in _load("ablation")["sets"][0]["columns"]}
    removed = {"full": "full, with the kick", "kick off": "kick off"}
    header = ["variant"]
    for s in _load("ablation")["sets"]:
        header += [f"{SET_LABELS[s['name']]} [cm]", "NEES", "s"]
    table = _md(header, _ablation_rows("ablation", now) + _ablation_rows("ablation_removed", removed))
    timing = _load("ablation")["calibrate_timing"]
    return (
        f"{table}\n\n`ppjax calibrate` with its defaults on {timing['n']} SpinDOE trajectories (held-out check "
        f"included): {timing['seconds']:.0f} s ({timing['machine']['cores']} cores, load "
        f"{timing['machine']['load_average'][0]:.1f})."
    )


def rebound_comparison() -> str:
    """docs/calibration.md: the rebound models held out on the recorded bounces and on the synthetic set whose
    truth is the friction model (tools/rebound_models.py): residual along the travel / across / vertical
    [m/s] and the fused error [cm] at 0.1 / 0.2 / 0.3 s."""
    data = _load("rebound_models")
    groups = [(SET_LABELS[k], v) for k, v in data["results"].items()] + [
        ("synthetic, friction truth", data["synthetic"])
    ]
    rows = []
    for label, g in groups:
        for model in ("linear", "speed", "friction", "learned"):
            r, h = g["residuals"][f"{model}/filter"], g["hitting"][f"{model}/bounce-fit"]["by_lead"]
            residual = "/".join(f"{r[k]:.2f}" for k in ("rms_travel", "rms_lateral", "rms_vertical"))
            errors = "/".join(_cm(h[lead]["median"]) for lead in ("0.10", "0.20", "0.30"))
            rows.append([label if model == "linear" else "", model, residual, errors])
    return _md(["set", "rebound", "held-out residual [m/s]", "fused error 0.1 / 0.2 / 0.3 s [cm]"], rows)


LEARNED_VARIANTS = {
    "refit": "refit (the former default)",
    "physical": "physical",
    "auto": "default",
    "auto, bounce couplings": "default, `--couplings bounces`",
    "auto, starting spread": "default, the starting spin prior spread",
}


def learned_rebound() -> str:
    """docs/calibration.md: the bounce options held out on both recorded sets (benchmarks/learned_rebound.py):
    the median fused error per lead [cm] of each variant, and its ratio to the refit."""
    rows = []
    for s in _load("learned_rebound")["sets"]:
        for v, label in LEARNED_VARIANTS.items():
            cells = []
            for b in range(len(s["leads"])):
                m = s["median"][v][b]
                cells.append(_cm(m) if v == "refit" else f"{_cm(m)} ({s['ratio'][v][b]:.2f})")
            rows.append([SET_LABELS[s["name"]] if v == "refit" else "", label, *cells])
    leads = _load("learned_rebound")["sets"][0]["leads"]
    return _md(["set", "bounces", *[f"{lead:g} s" for lead in leads]], rows)


BLOCKS = {
    "ablation": ablation_summary,
    "rebound_comparison": rebound_comparison,
    "learned_rebound": learned_rebound,
    "lead": lead_summary,
    "speed": speed_summary,
    "held_out_spindoe": lambda: held_out("spindoe"),
    "held_out_mpi": lambda: held_out("mpi"),
    "held_out_table1": held_out_table1,
    "yardstick": yardstick_summary,
    "tracker_latency": tracker_latency,
    **{f"evaluate_{n}_table1": (lambda n=n: evaluate_table1(n)) for n in EVALUATE_AXES},
    **{f"evaluate_{n}_leads": (lambda n=n: evaluate_leads(n)) for n in EVALUATE_AXES},
}


def render(name: str) -> str:
    if name not in BLOCKS:
        raise KeyError(f"no renderer for block {name!r} (benchmarks/report.py BLOCKS: {', '.join(BLOCKS)})")
    return BLOCKS[name]().rstrip("\n") + "\n"


def rewrite_blocks(text: str) -> str:
    """`text` with every generated block rendered again from the JSON."""
    return BLOCK.sub(lambda m: f"<!-- results:{m.group(1)} -->\n{render(m.group(1))}<!-- /results -->", text)


def write_blocks() -> list[Path]:
    changed = []
    for path in documents():
        text = path.read_text(encoding="utf-8")
        new = rewrite_blocks(text)
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(path)
    return changed


def with_tables(text: str, blocks: list[str], name: str = "benchmarks/README.md") -> str:
    """`text` with its tables section (between START and END) replaced by `blocks`."""
    if START not in text or END not in text:
        raise SystemExit(f"{name}: no {START} ... {END} markers to write between")
    before, rest = text.split(START, 1)
    _, after = rest.split(END, 1)
    note = (
        "<!-- written by `python benchmarks/report.py --write` from results/*.json: do not edit by hand -->"
    )
    body = "\n\n".join([note, *blocks])
    return f"{before}{START}\n{body}\n{END}{after}"


def write_readme(blocks: list[str], readme: Path = README) -> None:
    text = readme.read_text(encoding="utf-8")
    readme.write_text(with_tables(text, blocks, str(readme)), encoding="utf-8")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--block"]:
        for name in argv[1:] or BLOCKS:
            print(f"<!-- results:{name} -->\n{render(name)}<!-- /results -->")
        return
    write = "--write" in argv
    wanted = [a for a in argv if a != "--write"]
    blocks = sections(wanted)
    if write:
        if wanted:
            raise SystemExit("--write rewrites every table: give no benchmark names with it")
        write_readme(blocks)
        print(f"wrote {len(blocks)} tables into {README}")
        for path in write_blocks():
            print(f"rewrote the generated blocks of {path.relative_to(ROOT)}")
    else:
        print("\n\n".join(blocks))


if __name__ == "__main__":
    main()
