"""Reading back a .rrd file: which entities it holds, how many rows, and their values."""

from collections import Counter
from pathlib import Path

import rerun as rr


def summary(path: str | Path) -> dict[str, int]:
    """{entity path without the leading '/': temporal rows} of the recording in a .rrd file.

    Entities that hold only static data (e.g. a box's size) map to 0; rerun's own
    /__properties entity is left out.
    """
    rows: Counter[str] = Counter()
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        rows[entity] += 0 if chunk.is_static else chunk.num_rows
    return dict(rows)


def column(path: str | Path, entity: str, component: str, *, static: bool = False) -> list:
    """Every value of one component (e.g. 'Scalars:scalars', 'Transform3D:quaternion') of an entity, in file order."""
    entity = "/" + entity.lstrip("/")
    values: list = []
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        if chunk.entity_path != entity or chunk.is_static != static:
            continue
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            values.extend(batch.column(component).to_pylist())
    return values


def is_complete(path: str | Path) -> bool:
    """True when the .rrd file ends with rerun's footer, i.e. its writer was flushed and closed."""
    import rerun_bindings

    return bool(rerun_bindings.check_for_rrd_footer(str(path)))


def optimize(path: str | Path, rerun_exe: str, timeout_s: float = 60.0) -> str | None:
    """Compact a finished .rrd in place with `rerun rrd optimize` (few large chunks); None, or why it was left as is.

    The compacted copy is written beside the file and renamed over it only when complete, so an
    interrupted run leaves the original, still a valid recording.
    """
    import os
    import subprocess

    path = Path(path)
    tmp = path.with_name(f".{path.name}.optimizing")
    try:
        run = subprocess.run([rerun_exe, "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True,
                             text=True, timeout=timeout_s)
        if run.returncode != 0:
            return (run.stderr.strip().splitlines() or [f"exit {run.returncode}"])[-1]
        os.replace(tmp, path)
        return None
    except (OSError, subprocess.TimeoutExpired) as e:
        return str(e)
    finally:
        tmp.unlink(missing_ok=True)
