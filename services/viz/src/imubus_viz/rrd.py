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
