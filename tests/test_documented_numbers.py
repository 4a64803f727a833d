"""Every number of README.md, docs/*.md and benchmarks/README.md comes from benchmarks/results/*.json.

Two checks:

- *Generated blocks* (`<!-- results:NAME -->` ... `<!-- /results -->`, and benchmarks/README.md's tables
  section) must equal what `benchmarks/report.py` renders from the JSON now: a rerun that changes a figure
  fails here with the block's name until `python benchmarks/report.py --write` rewrites it.
- *Numbers in the prose* (outside generated blocks and code) must each equal, at the precision printed, a value
  of the results JSON the document draws on (`SOURCES`, plus any results file or benchmark script the paragraph
  names), in the unit printed (cm and mm from metres, ms and µs from seconds, % from fractions); or a default
  of the library (`ppjax.Model()`), a value of a shipped model file (`data/*.json`), or an entry of `DECLARED`
  with its reason. A stale figure fails as "README.md:183: 0.46 cm matches no value of real_data.json".

The check reads JSON and Markdown only (and builds the default model once): it belongs in the default run.
"""

from __future__ import annotations

import bisect
import importlib.util
import json
import re
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _report():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("report", ROOT / "benchmarks" / "report.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


report = _report()
DOCUMENTS = [p.relative_to(ROOT).as_posix() for p in report.documents()]

# The results JSON each document's prose draws on, by file stem (a stem `bench_*` stands for every stem that
# starts so). A paragraph that names a results file (`real_data.json`, `default_fusion.md`) or a benchmark script
# (`bench_tracker.py`) adds that file's JSON for its own numbers.
SOURCES = {
    "README.md": ("real_data", "default_fusion", "bench_*"),
    "docs/calibration.md": ("real_data*", "rebound_models", "small_sets", "sidespin_prior", "default_fusion"),
    "docs/data.md": (),
    "docs/evaluation.md": ("real_data*", "evaluate_*", "yardstick*"),
    "docs/export.md": ("bench_frozen", "bench_tracker"),
    "docs/glossary.md": (),
    "docs/model.md": ("real_data", "rebound_models", "default_fusion", "fusion_candidates"),
    "docs/performance.md": ("bench_*", "soak_tracker", "tracker_profile"),
    "docs/reliability.md": ("soak_tracker", "bench_tracker"),
    "benchmarks/README.md": ("*",),
}

# Numbers that are not measured: conventions, dataset facts, settings, the paper's and others' published figures.
# Each entry: (document or "*", the number as printed) -> why it needs no results JSON.
DECLARED = {
    ("*", "0.05"): "a lead time of the tables (bins 0.05 s wide)",
    ("*", "0.10"): "a lead time of the tables",
    ("*", "0.15"): "the plane rule: 0.15 s after the first bounce (ppjax evaluate's default)",
    ("*", "95"): "the 95% chi-square band of NEES and NIS",
    ("*", "200"): "the shipped synthetic set: 200 shots at 200 Hz (data/README.md)",
    ("*", "600"): "the shipped synthetic set's spin, up to 600 rad/s (data/README.md)",
    ("*", "143"): "SpinDOE's capture rate, ~143 Hz (the recordings' README)",
    ("*", "180"): "MPI's capture rate, ~180 Hz (the recordings' README)",
    (
        "*",
        "1.67",
    ): "the robot plane x = 1.67 m of the synthetic set and the benchmarks (benchmarks/_common.PLANE)",
    ("*", "1.525"): "the table's width, twice BallParams' table_y half-width 0.7625 m",
    ("*", "60"): "ppjax calibrate's held-out rule: k-fold under 60 trajectories",
    ("*", "1024"): "ppjax track/evaluate --chunk's default",
    ("*", "1,024"): "the trajectories per block of track (BLOCK_ROWS), a benchmark's shape",
    ("README.md", "572"): "the default test count (pytest --collect-only)",
    ("docs/data.md", "1.5"): "an example plane",
    ("docs/data.md", "4"): "an array shape: (4,) planes, four statuses",
    ("docs/data.md", "100"): "the loader's range of a camera's capture interval, 1 to 100 ms",
    ("docs/glossary.md", "6"): "the state NEES's degrees of freedom",
    ("docs/glossary.md", "0.175"): "the edge of the 0.2 s lead bin",
    ("docs/glossary.md", "0.225"): "the edge of the 0.2 s lead bin",
    ("docs/model.md", "100"): "an example spin for the sidespin kick's size",
    ("docs/model.md", "950"): "150 rev/s in rad/s, from the sourced range of play",
    ("docs/model.md", "1410"): "a cited paper's pages",
    ("docs/model.md", "39.6"): "Lin et al. 2020's published landing-point error",
    ("docs/evaluation.md", "39.6"): "Lin et al. 2020's published landing-point error",
    ("docs/export.md", "22,000"): "400 MB at about 8 kB per instruction: arithmetic on the measured cost",
    ("docs/performance.md", "381"): "400 MB in MiB",
    ("benchmarks/README.md", "2048"): "the matmul size of the peak measurement (_common.peak_flops)",
    ("docs/reliability.md", "22"): "the files of tests/bad_files/",
    ("docs/reliability.md", "100"): "the fault table's shot rate and gap (tests/test_reliability.py)",
    ("docs/reliability.md", "0.24"): "a fault of the table (tests/test_reliability.py)",
    ("docs/reliability.md", "24"): "a fault of the table (tests/test_reliability.py)",
    ("docs/reliability.md", "0.31"): "a fault of the table (tests/test_reliability.py)",
    ("docs/reliability.md", "2000"): "a fault of the table (tests/test_reliability.py)",
    ("docs/reliability.md", "40"): "the property tests' batches (tests/test_reliability.py)",
    ("docs/reliability.md", "320"): "the property tests' trajectories, 40 batches of 8",
    ("docs/reliability.md", "500"): "the float32 soak's capture rate (tests/test_reliability.py)",
    ("docs/reliability.md", "1.69"): "the time of a regression row the random search found (FOUND_ROWS)",
    ("docs/reliability.md", "72"): "the fault table's shot length L (tests/test_reliability.py)",
    ("docs/reliability.md", "8"): "the fault tests' batch shape, 8 x 96 captures (tests/test_reliability.py)",
    ("docs/performance.md", "24"): "the recording machine's memory (24 GiB) and Part B's 24 search steps",
}
# Measured figures that no stored results JSON holds (their runs wrote none): listed so that they stay visible,
# to be replaced by a generated block once their script writes a results JSON.
NO_JSON = {
    ("docs/performance.md", n): "tools/ekf_ablation.py --n 2048 (µs per update): no results JSON"
    for n in ("1.300", "1.125", "0.958", "1.079", "0.349")
} | {
    ("docs/reliability.md", n): "measured in tests/test_reliability.py, which asserts the bounds beside them"
    for n in ("1740", "960", "0.23", "0.09", "0.04", "4.3")
}
NO_JSON[("docs/performance.md", "73")] = (
    "a per-kernel XLA trace's share of the steps (section 1): no results JSON"
)
NO_JSON[("docs/performance.md", "18")] = "the covariance sweep by jax.vjp, tried and dropped: no results JSON"
NO_JSON[("docs/export.md", "13")] = "stripping the module's debug information, tried: no results JSON"
# Computed, not measured: chi-square band edges and medians (3 and 6 dof), sqrt(5) (a random walk's 5-step
# change over its 1-step change).
COMPUTED = [0.2158, 9.348, 2.366, 1.237, 14.45, 5**0.5]

UNIT = r"(?P<unit>\s?(?:%|×|x\b|cm\b|mm\b|ms\b|µs\b|us\b|s\b|m/s\b|m\b|MiB\b|MB\b|GiB\b|Hz\b|rad/s\b))?"
NUMBER = re.compile(
    r"(?<![\w.\-/:])(?P<num>\d{1,3}(?:,\d{3})+(?:\.\d+)?|\d+(?:\.\d+)?)(?![\w.]\d|[A-Za-z_]|-D\b)" + UNIT
)
# Numbers that name something rather than measure it: equations, figures, sections, parts, versions.
NAMING = re.compile(
    r"(?:eq\.|eqs\.|Eq\.|Fig\.|Table|[Ss]ection|Part|arXiv:|et al\.|jax|jaxlib|Python|\d+\.)\s?$"
)
# A year of a citation: "(2010)", "ICRA 2014", "Sensors 2020", "et al. 2023".
YEAR = re.compile(r"^(?:19|20)\d\d$")
# Array shapes such as (N, T, 3) and (4,).
SHAPE = re.compile(r"\((?:\s*(?:N|T|K|L|\d+)\s*,)+\s*(?:N|T|K|L|\d+)?\s*\)")
# Scales from the JSON's SI units and fractions to the printed unit; a number without a unit tries them all.
SCALES = {
    "%": (100.0, 1.0),
    "cm": (100.0, 1.0),
    "mm": (1e3, 1.0),
    "ms": (1e3, 1.0),
    "µs": (1e6, 1.0),
    "us": (1e6, 1.0),
    "s": (1.0,),
    "m": (1.0,),
    "m/s": (1.0,),
    "×": (1.0,),
    "x": (1.0,),
    "MiB": (1.0,),
    "MB": (1.0,),
    "GiB": (1.0, 2**-10),
    "Hz": (1.0,),
    "rad/s": (1.0,),
    "": (1.0, 100.0, 1e3, 1e6),
}


# Per-item records (a row per trajectory, a fit's log, a memory trace, a run per repeat): no document quotes
# them one by one, and their thousands of values would match almost any number.
PER_ITEM = {"rows", "log", "rss_mib", "windows"}


def _leaves(x, out: list[float]) -> None:
    if isinstance(x, bool):
        return
    if isinstance(x, (int, float)):
        out.append(abs(float(x)))
    elif isinstance(x, dict):
        for k, v in x.items():
            if k not in PER_ITEM:
                _leaves(v, out)
    elif isinstance(x, list):
        for v in x:
            _leaves(v, out)


def _values(payload) -> list[float]:
    out: list[float] = []
    _leaves(payload, out)
    return sorted(set(out))


RESULT_VALUES = {p.stem: _values(json.loads(p.read_text())) for p in sorted(RESULTS.glob("*.json"))}


def _constants() -> list[float]:
    """The library's defaults and the shipped model files: quoted as facts of the model, not as measurements."""
    import ppjax

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.json"
        ppjax.save_model(ppjax.Model(), path)
        payloads = [json.loads(path.read_text())]
    payloads += [json.loads(p.read_text()) for p in sorted((ROOT / "data").glob("*.json"))]
    return _values([payloads, COMPUTED])


CONSTANTS = _constants()


def _stems(patterns) -> list[str]:
    out = []
    for pattern in patterns:
        regex = re.compile(re.escape(pattern).replace(r"\*", ".*") + "$")
        out += [s for s in RESULT_VALUES if regex.match(s)]
    return sorted(set(out))


def _matches(x: float, decimals: int, scales, values: list[float]) -> bool:
    tol = 0.5 * 10.0**-decimals * (1 + 1e-9)
    for s in scales:
        lo, hi = (x - tol) / s, (x + tol) / s
        i = bisect.bisect_left(values, lo)
        if i < len(values) and values[i] <= hi:
            return True
    return False


def _blank(m: re.Match) -> str:
    """The match replaced by spaces, its line breaks kept, so that line numbers and columns stay."""
    return re.sub(r"[^\n]", " ", m.group(0))


def prose(text: str) -> str:
    """`text` without generated blocks, code (fenced blocks, inline spans), comments and link targets."""
    text = report.BLOCK.sub(_blank, text)
    text = re.sub(r"<!-- tables:start -->.*?<!-- tables:end -->", _blank, text, flags=re.S)
    text = re.sub(r"^```.*?^```", _blank, text, flags=re.S | re.M)
    text = re.sub(r"<!--.*?-->", _blank, text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", _blank, text)
    text = SHAPE.sub(_blank, text)
    text = re.sub(r"\]\([^)\s]*\)", _blank, text)
    return re.sub(r"https?://\S+|github\.com/\S+", _blank, text)


def _paragraph_sources(paragraph: str) -> list[str]:
    named = re.findall(r"(\w+)\.(?:json|md|py)\b", paragraph)
    out = []
    for name in named:
        out += [s for s in RESULT_VALUES if s == name or s.startswith(name + "_")]
    return out


def stale_numbers(doc: str) -> list[str]:
    """'doc:line: number unit matches no value of ...' for each number of the prose that nothing holds."""
    text = prose((ROOT / doc).read_text(encoding="utf-8"))
    sources = _stems(SOURCES[doc])
    errors = []
    line_no = 1
    for paragraph in re.split(r"(\n\s*\n)", text):
        if paragraph.strip() == "" and "\n" in paragraph:
            line_no += paragraph.count("\n")
            continue
        stems = sorted(set(sources) | set(_paragraph_sources(paragraph)))
        values = sorted({v for s in stems for v in RESULT_VALUES[s]})
        for m in NUMBER.finditer(paragraph):
            if NAMING.search(paragraph[max(0, m.start() - 12) : m.start()]):
                continue
            num, unit = m.group("num"), (m.group("unit") or "").strip()
            if (doc, num) in DECLARED or ("*", num) in DECLARED or (doc, num) in NO_JSON:
                continue
            if YEAR.match(num):
                continue
            decimals = len(num.split(".")[1]) if "." in num else 0
            x = float(num.replace(",", ""))
            if _matches(x, decimals, (1.0,), CONSTANTS):
                continue
            if _matches(x, decimals, SCALES[unit], values):
                continue
            line = line_no + paragraph.count("\n", 0, m.start())
            where = ", ".join(f"{s}.json" for s in stems) or "none (SOURCES)"
            errors.append(f"{doc}:{line}: {num}{' ' + unit if unit else ''} matches no value of {where}")
        line_no += paragraph.count("\n")
    return errors


def test_the_checked_documents_are_every_document():
    assert set(DOCUMENTS) == set(SOURCES), "SOURCES names each document of report.documents() once"


@pytest.mark.parametrize("doc", DOCUMENTS)
def test_generated_blocks_are_the_json(doc):
    text = (ROOT / doc).read_text(encoding="utf-8")
    stale = []
    for m in report.BLOCK.finditer(text):
        name, body = m.group(1), m.group(2)
        line = text.count("\n", 0, m.start()) + 1
        want = report.render(name)
        if body != want:
            diff = next(
                (i, a, b)
                for i, (a, b) in enumerate(zip(body.splitlines() + [""], want.splitlines() + [""]))
                if a != b
            )
            stale.append(
                f"{doc}:{line + 1 + diff[0]}: block {name!r} is stale: {diff[1]!r} where the JSON gives "
                f"{diff[2]!r} (python benchmarks/report.py --write)"
            )
    if doc == "benchmarks/README.md":
        tables = report.with_tables(text, report.sections())
        if tables != text:
            stale.append(f"{doc}: the tables section is stale (python benchmarks/report.py --write)")
    assert not stale, "\n".join(stale)


@pytest.mark.parametrize("doc", DOCUMENTS)
def test_prose_numbers_are_in_the_json(doc):
    errors = stale_numbers(doc)
    assert not errors, f"{len(errors)} numbers of {doc} match no results JSON:\n" + "\n".join(errors)


def test_a_stale_number_is_named_with_its_line(tmp_path, monkeypatch):
    """The message a figure left behind by a rerun gives: document, line, number, where it was looked for."""
    doc = tmp_path / "README.md"
    doc.write_text("Results.\n\nSpinDOE 0.2 s ahead: 4.22 cm, the polynomial 6.95 cm.\n", encoding="utf-8")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (error,) = stale_numbers("README.md")  # 4.22 is SpinDOE's speed-model error, 6.95 no column's
    assert error.startswith("README.md:3: 6.95 cm matches no value of ") and "real_data.json" in error
