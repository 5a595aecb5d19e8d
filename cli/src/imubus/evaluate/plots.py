"""PNG plots of an evaluation (matplotlib, Agg backend: no display needed)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)
import numpy as np  # noqa: E402

POINTS = 1500  # bins across the plot: each shows the worst error inside it, so spikes stay visible


def _envelope(t: np.ndarray, err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(bin start times, max error per bin), NaN where a bin has no truth."""
    edges = np.linspace(t[0], t[-1], POINTS + 1)
    idx = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, POINTS - 1)
    peak = np.full(POINTS, np.nan)
    ok = np.isfinite(err)
    np.fmax.at(peak, idx[ok], err[ok])
    return edges[:-1], peak


def error_over_time(path: Path, name: str, t: np.ndarray, moving: np.ndarray, errors: dict[str, np.ndarray]) -> None:
    """Inclination error over time, one line per algorithm, motion phases shaded."""
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    t = t - t[0]
    edges = np.flatnonzero(np.diff(np.r_[0, moving.astype(int), 0]))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[a], t[b - 1], color="0.92", zorder=0, label="moving" if k == 0 else None)
    for k, (label, err) in enumerate(errors.items()):
        x, y = _envelope(t, err)
        # Past the ten default colours, the line style tells the algorithms apart.
        ax.step(x, np.maximum(y, 1e-3), where="post", lw=0.9, ls=("-", "--", ":")[k // 10 % 3], label=label)
    ax.set_yscale("log")
    ax.set_xlabel("time, s")
    ax.set_ylabel("inclination error, ° (max per bin)")
    ax.set_title(f"{name}: inclination error")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def bars(path: Path, name: str, scores: dict[str, dict]) -> None:
    """RMSE and p95 during motion, and RMSE overall, per algorithm."""
    labels = [k for k, s in scores.items() if "error" not in s]
    series = [("RMSE motion", "motion", "rmse_deg"), ("p95 motion", "motion", "p95_deg"),
              ("RMSE overall", "overall", "rmse_deg")]
    x = np.arange(len(labels))
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(labels) + 2), 4.5), dpi=100)
    for k, (title, part, key) in enumerate(series):
        vals = [scores[lab][part][key] for lab in labels]
        ax.bar(x + (k - 1) * width, [np.nan if v is None else v for v in vals], width, label=title)
    ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
    ax.set_yscale("log")  # the figures span from tenths of a degree to tens
    ax.set_ylabel("inclination error, °")
    ax.set_title(f"{name}: error per algorithm")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
