"""docs/fusion.md: one section per registered algorithm (docstrings, parameters, kept notes) and the evaluation."""

import dataclasses
import inspect
import os
import re
from pathlib import Path

from imubus_fuse import filters
from imubus_fuse.filters.base import range_text

REGENERATE = "imubus eval --algorithm all ../shared/data/broad/*.csv --out docs/eval --doc docs/fusion.md"
_NOTES = re.compile(r"<!-- notes:(?P<key>[A-Za-z0-9_.-]+) -->\n(?P<body>.*?)<!-- /notes:(?P=key) -->", re.S)

INTRO = """\
Every algorithm is one file in `services/fuse/src/imubus_fuse/filters/` with a parameters dataclass
and a class with the common interface (`filters/base.py`: `update()` one sample, `run_batch()` many,
which a filter implements as `run_samples()` on input records); registering it makes it available to
the fuse service, `imubus-fuse --input` (offline), `imubus eval` and the conformance tests. All are 6D filters (accelerometer + gyro, no magnetometer): they estimate
the direction of gravity ("up", the seed's Rest) and have no yaw reference.

Every sample goes through one driver (`filters/driver.py`): the input guard (non-finite or absurd
readings, time that does not increase, time jumps), the numeric safety net (a broken state is never
published) and the batch loop. imubus's own filters are compiled kernels: a typed state record and
a parameters record in SI (each parameter declares its unit; one that is not SI says so in its
name, `_dps`, `_deg`, `_g`, `_g_per_s`), an `init`, a `step` and an `output` function, and the same
compiled loop for `update()` and `run_batch()`. `vqf` and `fusion` step their libraries from Python
after the same guard. `smoother` and `vqf_offline` are offline only: they estimate each sample from
the whole recording, so `imubus-fuse --input` and `imubus eval` run them and the live service
refuses them (`--algorithm all` means the live ones there).

Running several side by side: `imubus-fuse --algorithm starlino,vqf` (or `--algorithm all`) fuses
one subscription of `imu/<device>/calibrated` into one key per algorithm,
`imu/<device>/attitude/<algorithm>`. Each algorithm runs in its own worker thread with its own
bounded queue (`--queue-batches`, default 256 batches): one that is slower than its input drops
its oldest queued batch (counted as `dropped_<alg>_queue_full`, the next published sample flagged
GAP) instead of holding up the others. A single algorithm has no other to hold up: it runs in the
subscriber's thread, without the hand-off to a worker (which costs more than fusing a small batch),
and a stream faster than it can take backs up as on a slow link. An algorithm that raises is
counted (`dropped_<alg>_failed`), logged, and restarted from reset with the next batch; after
`--max-failures` failures (default 10) it is disabled for the rest of the run (state `disabled` in
the status detail) and the others carry on.
Every filter restarts at the first sample of a new `calibration_id` (a new gyro zero, measured
while the device is still), so the error of the zero it replaced does not linger.
Parameters: `--param NAME=VALUE` with one algorithm, `--param ALG.NAME=VALUE` with several.
`imubus up --algorithm a,b,c` passes the list on; its progress line follows the first.
Offline, `imubus-fuse --input CAL.csv --output ATT.csv` runs one algorithm per file: run it once
per algorithm, or compare several against a ground truth with `imubus eval`.
"""

SCORING = """\
Inclination error: the angle between the estimated and the true up direction R(q)ᵀ·[0, 0, 1].
The figure is its RMSE over the rows marked `moving` with finite truth. Full tables (p95, max,
overall, convergence from a start 90° off, bias error where the true bias is known, speed) and
plots are in [{results}]({results}). Convergence is measured against the same filter started
normally, so it measures the transient alone, not the accuracy.
"""


def _docstrings(cls) -> str:
    """The module's and the class's docstrings, as paragraphs."""
    parts = [inspect.getdoc(inspect.getmodule(cls)), inspect.getdoc(cls)]
    seen, out = set(), []
    for p in parts:
        if p and p not in seen:
            seen.add(p)
            out.append(p.strip())
    return "\n\n".join(out)


def _parameters(cls) -> str:
    defaults = cls.Params()
    lines = ["| parameter | default | unit | range | meaning |", "|---|---|---|---|---|"]
    for f in dataclasses.fields(cls.Params):
        limits = range_text(f, (("≥", "ge"), (">", "gt"), ("≤", "le"), ("<", "lt")))
        meaning = f.metadata.get("help", "").replace("|", "\\|")  # a bar inside a cell would end it
        lines.append(f"| `{f.name}` | {getattr(defaults, f.name)} | {f.metadata.get('unit', '')} | {limits or 'any'} "
                     f"| {meaning} |")
    return "\n".join(lines)


def _notes(key: str, kept: dict[str, str]) -> str:
    return f"<!-- notes:{key} -->\n{kept.get(key, '')}<!-- /notes:{key} -->"


def render(summary: str, results_link: str, kept: dict[str, str], split: list[str], timed: list[str] = ()) -> str:
    """The document's text, with the notes blocks of `kept` put back in place."""
    out = ["# Fusion algorithms", "",
           f"Generated by `{REGENERATE}` (run from the repository root); edit the notes blocks only, "
           "regeneration keeps them and rewrites the rest from the filters' docstrings and parameters.", "",
           INTRO, _notes("intro", kept), "", "## Algorithms", ""]
    for name in filters.names():
        cls = filters.get(name)
        out += [f"### {name}", "", _docstrings(cls), "", _notes(name, kept), "",
                f"Parameters (`--param {name}.NAME=VALUE` in `imubus eval`):", "", _parameters(cls), ""]
    out += ["## Evaluation", "", SCORING.format(results=results_link)]
    out += split + ([""] if split else [])
    out += ["RMSE of the inclination error during motion, degrees (best of each recording in bold):", "",
            summary, ""] + list(timed) + [_notes("evaluation", kept), ""]
    return "\n".join(out)


def write(path: Path, summary: str, out_dir: Path, tunings, recordings: list[str], timed: list[str] = ()) -> None:
    """(Re)write the document at path, keeping its notes blocks."""
    from .report import split_text

    kept = {}
    if path.exists():
        kept = {m["key"]: m["body"] for m in _NOTES.finditer(path.read_text(encoding="utf-8"))}
    link = os.path.relpath(out_dir / "results.md", path.parent if str(path.parent) else ".")
    split = [split_text(t.train, [r for r in recordings if r not in t.train]) for t in tunings]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(summary, link, kept, split, timed), encoding="utf-8")
