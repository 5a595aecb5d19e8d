"""The evaluation's tables (Markdown) and its machine-readable results (JSON)."""

import json
import math
from pathlib import Path

from . import metrics

COLUMNS = [  # (header, path into the scores dict, digits)
    ("RMSE motion °", ("motion", "rmse_deg"), 2),
    ("RMSE motion, offset removed °", ("motion_offset", "rmse_deg"), 2),
    ("p95 motion °", ("motion", "p95_deg"), 2),
    ("max motion °", ("motion", "max_deg"), 1), ("RMSE overall °", ("overall", "rmse_deg"), 2),
    ("p95 overall °", ("overall", "p95_deg"), 2), ("max overall °", ("overall", "max_deg"), 1),
    ("convergence s", ("convergence_s",), 2), ("bias error °/s", ("bias_error_dps",), 3),
    ("samples/s", ("samples_per_s",), 0),
]


def value(scores: dict, path: tuple):
    for key in path:
        if not isinstance(scores, dict):
            return None
        scores = scores.get(key)
    return scores


def fmt(x, digits: int = 2) -> str:
    """A number for a table; n/a for a missing one."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if digits == 0:
        return f"{x:,.0f}"
    return f"{x:.{digits}f}"


def _row(cells) -> str:
    return "| " + " | ".join(cells) + " |"


def recording_table(specs: list[metrics.Spec], results: dict) -> str:
    """One recording: a row per algorithm with every score."""
    lines = [_row(["algorithm"] + [c[0] for c in COLUMNS]), _row(["---"] + ["---:"] * len(COLUMNS))]
    for spec in specs:
        scores = results.get(spec.label, {})
        if "error" in scores:
            lines.append(_row([spec.label, f"failed: {scores['error']}"] + [""] * (len(COLUMNS) - 1)))
            continue
        cells = [fmt(value(scores, path), digits) for _, path, digits in COLUMNS]
        if value(scores, ("convergence_s",)) is None and "convergence_s" in scores:
            cells[[c[1] for c in COLUMNS].index(("convergence_s",))] = "never"
        lines.append(_row([spec.label] + cells))
    return "\n".join(lines)


def column_title(name: str, train: set[str]) -> str:
    return f"{name} (train)" if name in train else name


def summary_table(specs: list[metrics.Spec], recordings: list[str], results: dict, train: set[str] = frozenset(),
                  part: str = "motion") -> str:
    """RMSE during motion (part: "motion", or "motion_offset" against the time-shifted reference):
    algorithms as rows, recordings as columns, the best of each column in bold."""
    lines = [_row(["algorithm"] + [column_title(r, train) for r in recordings]),
             _row(["---"] + ["---:"] * len(recordings))]
    best = {}
    for r in recordings:
        vals = [value(results[r].get(s.label, {}), (part, "rmse_deg")) for s in specs]
        vals = [v for v in vals if v is not None]
        best[r] = min(vals) if vals else None
    for spec in specs:
        cells = []
        for r in recordings:
            v = value(results[r].get(spec.label, {}), (part, "rmse_deg"))
            text = fmt(v)
            # Bold what rounds to the best figure: equal-looking numbers get equal treatment.
            cells.append(f"**{text}**" if v is not None and fmt(v) == fmt(best[r]) else text)
        lines.append(_row([spec.label] + cells))
    return "\n".join(lines)


def offsets_text(recordings: list[dict]) -> str:
    """One line: each recording's estimated time offset between the IMU and its reference."""
    parts = []
    for rec in recordings:
        off = rec.get("time_offset")
        shown = "n/a" if off is None else f"{off['ms']:+.2f} ms ({off['samples']:+.2f} samples)"
        parts.append(f"{rec['name']} {shown}")
    return "Time offset (the IMU later than its reference by): " + ", ".join(parts) + "."


def offset_section(specs: list[metrics.Spec], recordings: list[dict], results: dict, train: set[str]) -> list[str]:
    """The time offsets and the summary scored against the reference shifted by them (Markdown lines)."""
    if not any(rec.get("time_offset") for rec in recordings):
        return []
    return [offsets_text(recordings), "",
            "RMSE during motion (°) against the reference shifted by that offset, best of each recording in bold:",
            "", summary_table(specs, [r["name"] for r in recordings], results, train, "motion_offset"), ""]


def split_text(train: list[str], test: list[str]) -> str:
    """The train/test statement for tuned rows."""
    return (f"Tuned on (train): {', '.join(train)}. Reported on (test): {', '.join(test) or 'none'}. "
            "Figures of tuned rows on training recordings are marked (train) and are not a fair test.")


def markdown(recordings: list[dict], specs: list[metrics.Spec], results: dict, tunings: list, plots: dict,
             command: str) -> str:
    """The whole results.md."""
    names = [r["name"] for r in recordings]
    train = {n for t in tunings for n in t.train}
    out = ["# Fusion evaluation", "", f"Produced by `{command}`.", "",
           "Inclination error: the angle between the estimated and the true up direction, degrees.", "",
           "## Summary: RMSE during motion (°), best of each recording in bold", "",
           summary_table(specs, names, results, train), ""]
    timing = offset_section(specs, recordings, results, train)
    if timing:
        out += ["## Timing", ""] + timing
    for t in tunings:
        out += [f"### Tuning {t.algorithm}", "", split_text(t.train, [n for n in names if n not in t.train]), "",
                _row(["candidate", "mean RMSE motion ° (train)"]), _row(["---", "---:"])]
        out += [_row([" ".join(c["assignments"]), fmt(c["mean_rmse_deg"], 3)
                      + (" **chosen**" if c["assignments"] == t.best else "")]) for c in t.candidates]
        out.append("")
    out += ["## Definitions", ""] + [f"- **{k}**: {v}" for k, v in metrics.DEFINITIONS.items()] + [""]
    for rec in recordings:
        n = rec["name"]
        out += [f"## {column_title(n, train)}", "",
                f"`{rec['path']}`: {rec['samples']} samples, {rec['duration_s']:.1f} s at {rec['rate_hz']:.1f} Hz "
                f"({rec['kind']}); truth on {100 * rec['truth_fraction']:.1f} % of the rows; "
                f"{rec['moving_samples']} rows scored as motion, moving from {rec['moving_source']}; "
                f"true gyro bias: {rec['bias_source']}." + (f" Calibration: {rec['calibration']}." if rec["calibration"] else ""),
                "", recording_table(specs, results[n]), ""]
        out += [f"![{kind}]({path})" for kind, path in plots.get(n, {}).items()] + [""]
    return "\n".join(out)


def _clean(x):
    """JSON-safe: NaN and infinities become null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def write(out_dir: Path, recordings: list[dict], specs: list[metrics.Spec], results: dict, tunings: list,
          plots: dict, command: str) -> tuple[Path, Path]:
    """Write results.md and results.json into out_dir; returns their paths."""
    md = out_dir / "results.md"
    md.write_text(markdown(recordings, specs, results, tunings, plots, command), encoding="utf-8")
    data = {"command": command, "definitions": metrics.DEFINITIONS, "recordings": recordings,
            "algorithms": [{"label": s.label, "name": s.name, "assignments": s.assignments, "tuned": s.tuned,
                            "params": s.params()} for s in specs],
            "results": results, "tuning": [t.as_dict() for t in tunings], "plots": plots}
    js = out_dir / "results.json"
    js.write_text(json.dumps(_clean(data), indent=1, allow_nan=False), encoding="utf-8")
    return md, js
