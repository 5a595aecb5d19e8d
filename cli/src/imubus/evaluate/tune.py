"""Grid search of algorithm parameters on training recordings, by mean RMSE during motion."""

import itertools
from dataclasses import dataclass

import numpy as np
from imubus_fuse import filters

from . import metrics
from .loaders import Recording


@dataclass
class Grid:
    """Values to try for one parameter of one algorithm."""

    algorithm: str
    param: str
    values: list[str]


def parse_grid(text: str) -> Grid:
    """'ALG.PARAM=V1,V2,...' -> Grid; ValueError if the algorithm, parameter or a value is not valid."""
    lhs, sep, rhs = text.partition("=")
    algorithm, dot, param = lhs.strip().rpartition(".")
    values = [v.strip() for v in rhs.split(",") if v.strip()]
    if not (sep and dot and algorithm and param and values):
        raise ValueError(f"--tune {text!r} is not ALG.PARAM=V1,V2,...")
    cls = filters.get(algorithm)
    for v in values:
        cls.Params.from_strings([f"{param}={v}"])  # ParamError names what is wrong
    return Grid(algorithm, param, values)


@dataclass
class Tuning:
    """The outcome for one algorithm: every candidate's mean RMSE and the winner."""

    algorithm: str
    train: list[str]  # recording names
    candidates: list[dict]  # {"assignments": [...], "mean_rmse_deg": float|None, "per_recording": {...}}
    best: list[str]  # the winning assignments ("NAME=VALUE")

    def as_dict(self) -> dict:
        return {"algorithm": self.algorithm, "train": self.train, "criterion": "mean RMSE during motion, deg",
                "candidates": self.candidates, "best": self.best}


def tune(base: metrics.Spec, grids: list[Grid], train: list[Recording], progress=None) -> Tuning:
    """Try every combination of the grids' values (on top of base's parameters) on the training set."""
    names = [g.param for g in grids]
    candidates = []
    for combo in itertools.product(*(g.values for g in grids)):
        chosen = [f"{n}={v}" for n, v in zip(names, combo)]
        spec = metrics.Spec(base.label, base.name, [a for a in base.assignments
                                                     if a.partition("=")[0].strip() not in names] + chosen)
        per = {}
        for rec in train:
            res, _ = metrics.run(spec, rec)
            err = metrics.inclination_error_deg(res.up, rec.q_true)
            per[rec.name] = metrics.summary(err, rec.moving & rec.has_truth)["rmse_deg"]
        scored = [v for v in per.values() if v is not None]
        mean = float(np.mean(scored)) if len(scored) == len(per) and scored else None
        candidates.append({"assignments": chosen, "mean_rmse_deg": mean, "per_recording": per})
        if progress:
            shown = "n/a" if mean is None else f"{mean:.3f}°"
            progress(f"tune {base.name} {' '.join(chosen)}: mean RMSE during motion {shown} on {len(train)} file(s)")
    ranked = [c for c in candidates if c["mean_rmse_deg"] is not None]
    if not ranked:
        raise ValueError(f"cannot tune {base.name}: the training recordings have no scored motion")
    best = min(ranked, key=lambda c: c["mean_rmse_deg"])  # min keeps the first of equal scores
    return Tuning(base.name, [r.name for r in train], candidates, best["assignments"])
