"""Figures of an evaluation (`evaluate_set`'s result): the paper's Fig. 3 (`plot_positions`) and Fig. 4
(`plot_hit_predictions`), and the error against lead time (`plot_lead_time_errors`); `save_figures` writes them
all as PNGs. Needs matplotlib (the `plot` extra); imported only when figures are asked for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._atomic import atomic_path

METHOD_STYLE = {
    "fused": ("ppjax fused", "C0"),
    "unfiltered": ("ppjax unfiltered", "C1"),
    "polynomial": ("polynomial fit", "C2"),
    "ekf_no_spin": ("EKF without spin", "C3"),
    "oracle": ("oracle (true spin, coefficients)", "C4"),
}


def _plt():
    try:
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("figures need matplotlib: pip install 'ppjax[plot]'") from err
    return plt


def plot_positions(arrays: dict, i: int, title: str = ""):
    """Paper Fig. 3: captured vs filtered positions of trajectory `i`, x, y, z against time, and below them
    the size of the error (against the truth on synthetic sets, else the captured-minus-filtered residual).

    `arrays` is `evaluate_set(...)["arrays"]`, `i` a row of the set (`arrays["examples"]` lists a few).
    **Returns:** the matplotlib figure."""
    plt = _plt()
    t, pos, mask = arrays["t"][i], arrays["pos"][i], arrays["mask"][i]
    state, filt = arrays["state"][i], arrays["filtered"][i] & mask
    t0 = t[mask][0]
    ratios = {"height_ratios": [3, 3, 3, 2]}
    fig, axes = plt.subplots(4, 1, figsize=(6.4, 7.6), sharex=True, gridspec_kw=ratios)
    true_state = arrays.get("true_state")
    truth = None if true_state is None else true_state[i]
    for k, (ax, lab) in enumerate(zip(axes, "xyz")):
        ax.plot(t[mask] - t0, pos[mask, k], ".", ms=3, color="0.5", label="captured")
        ax.plot(t[filt] - t0, state[filt, k], "-", lw=1.2, color="C0", label="filtered")
        if truth is not None:
            ax.plot(t[mask] - t0, truth[mask, k], ":", lw=1, color="k", label="truth")
        ax.set_ylabel(f"{lab} [m]")
        ax.grid(alpha=0.3)
    ax = axes[3]
    if truth is not None:
        cap_err = 1e2 * np.linalg.norm(pos[mask] - truth[mask, :3], axis=1)
        fil_err = 1e2 * np.linalg.norm(state[filt, :3] - truth[filt, :3], axis=1)
        ax.plot(t[mask] - t0, cap_err, ".", ms=3, color="0.5", label="captured")
        ax.plot(t[filt] - t0, fil_err, "-", lw=1.2, color="C0", label="filtered")
        ax.set_ylabel("|error| [cm]")
        ax.legend(loc="upper right", fontsize=8)
    else:
        resid = 1e2 * np.linalg.norm(pos[filt] - state[filt, :3], axis=1)
        ax.plot(t[filt] - t0, resid, ".", ms=3, color="C0")
        ax.set_ylabel("|capt. - filt.| [cm]")
    ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time since the first capture [s]")
    fig.suptitle(title or f"Fig. 3: captured and filtered positions ({arrays['names'][i]})", fontsize=10)
    fig.tight_layout()
    return fig


def hit_panels(plane) -> list[int]:
    """The components of the hitting point `plot_hit_predictions` shows: x, y, z and t, less a position axis the plane is
    perpendicular to (on such a plane that coordinate is the plane's offset at every capture: a flat line)."""
    normal = np.asarray(plane, np.float64)[:3]
    return [k for k in range(3) if abs(normal[k]) < 1 - 1e-9] + [3]


def plot_hit_predictions(arrays: dict, i: int, title: str = ""):
    """Paper Fig. 4: the hitting point predicted at each capture of trajectory `i`, unfiltered vs fused, and
    the reference crossing (the true one, or the one interpolated from the captures), against the time left
    to the crossing. `arrays`, `i` as for `plot_positions`. **Returns:** the matplotlib figure."""
    plt = _plt()
    hit_raw, raw_valid = arrays["methods"]["unfiltered"]
    hit, fused_valid = arrays["methods"]["fused"]
    use = arrays["use"][i]
    lead = arrays["lead"][i]
    truth = arrays["truth"][i]
    reference = arrays.get("reference", "true crossing")
    r, f = use & raw_valid[i], use & fused_valid[i]
    panels = hit_panels(arrays["plane"][i])
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.4, 1.9 * len(panels)), sharex=True)
    for k, ax in zip(panels, axes):
        lab = ("x [m]", "y [m]", "z [m]", "t [s]")[k]
        ax.plot(lead[r], hit_raw[i, r, k], ".", ms=3, color="C1", label="unfiltered $H_k$")
        ax.plot(lead[f], hit[i, f, k], "-", lw=1.2, color="C0", label=r"fused $\bar H_k$")
        ax.axhline(truth[k], ls="--", lw=1, color="k", label=reference)
        vals = np.concatenate([hit_raw[i, r, k], hit[i, f, k], [truth[k]]])
        lo, hi = np.percentile(vals, [2, 98]) if vals.size > 5 else (vals.min(), vals.max())
        pad = max(hi - lo, 1e-3) * 0.3
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("lead time: time left to the crossing [s]")
    axes[-1].invert_xaxis()
    fig.suptitle(title or f"Fig. 4: predicted hitting point ({arrays['names'][i]})", fontsize=10)
    fig.tight_layout()
    return fig


def plot_lead_time_errors(summary: dict, title: str = ""):
    """Median (solid) and 90th percentile (dashed) of the position and time errors against lead time, per
    method. `summary` is `evaluate_set(...)["summary"]`. **Returns:** the matplotlib figure."""
    plt = _plt()
    lt = summary["lead_time"]
    lead = np.asarray(lt["lead_times"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, rec in lt["methods"].items():
        label, color = METHOD_STYLE.get(name, (name, None))
        for ax, key, scale in ((axes[0], "pos", 1e2), (axes[1], "time", 1e3)):
            med = np.array([np.nan if v is None else v * scale for v in rec[f"{key}_median"]])
            p90 = np.array([np.nan if v is None else v * scale for v in rec[f"{key}_p90"]])
            ax.plot(lead, med, "-o", ms=3, color=color, label=label)
            ax.plot(lead, p90, "--", lw=1, color=color)
    axes[0].set_ylabel("|position error| [cm]")
    axes[1].set_ylabel("|time error| [ms]")
    for ax in axes:
        ax.set_xlabel("lead time [s]")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    fig.suptitle(
        title or f"Error against lead time ({summary.get('name', '')}): median solid, p90 dashed", fontsize=10
    )
    fig.tight_layout()
    return fig


def save_figures(result: dict, folder, prefix: str = "") -> list[Path]:
    """Write Fig. 3 and Fig. 4 for the example trajectories and the lead-time figure as PNGs into `folder`
    (each file all or nothing; names `<prefix>_fig3_<name>.png`, `<prefix>_fig4_<name>.png`,
    `<prefix>_lead_time.png`): what `ppjax evaluate --plots` writes. `result` is `evaluate_set`'s result.

    **Returns:** the paths written.
    """
    if not isinstance(result, dict) or not {"arrays", "summary"} <= set(result):
        raise TypeError("save_figures takes the result of evaluate_set (a dict with 'summary' and 'arrays')")
    plt = _plt()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays, summary = result["arrays"], result["summary"]
    stem = f"{prefix}_" if prefix else ""
    written = []

    def save(fig, name):
        path = folder / f"{stem}{name}.png"
        try:
            with atomic_path(path) as tmp:  # an interrupted run leaves no half-written PNG
                fig.savefig(tmp, dpi=110, format="png")
        finally:
            plt.close(fig)
        written.append(path)

    for i in arrays["examples"]:
        tag = str(arrays["names"][i]).replace("/", "_")
        save(plot_positions(arrays, int(i)), f"fig3_{tag}")
        save(plot_hit_predictions(arrays, int(i)), f"fig4_{tag}")
    save(plot_lead_time_errors(summary), "lead_time")
    return written
