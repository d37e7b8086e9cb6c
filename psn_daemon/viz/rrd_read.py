"""Read an .rrd file back into numpy columns (for tests, tools and quick checks). pyarrow only.

``read_rrd(path)`` returns ``{entity: {"t": int64 ns (sorted), "<Archetype:component>": rows}}``;
static rows are under ``entity + "#static"``. Files without a footer (a run that was killed)
are read too.
"""

from __future__ import annotations

import logging
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

from psn_daemon.viz import style

log = logging.getLogger(__name__)


def read_rrd(path: str | Path, timeline: str = style.TIMELINE) -> dict[str, dict[str, Any]]:
    """All rows of every recording in ``path``, by entity (see the module docstring)."""
    out: dict[str, dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # "RRD file has no footer" for killed runs
        chunks = list(RrdReader(str(path)).stream())
    for c in chunks:
        rb = c.to_record_batch()
        key = c.entity_path + ("#static" if c.is_static else "")
        if not c.is_static and timeline not in rb.schema.names:
            continue
        for name in rb.schema.names:
            if name.startswith("rerun.") or name == "log_time":
                continue
            col = rb.column(name)
            if name == timeline:
                out[key]["t"].extend(col.cast(pa.int64()).to_pylist())
            elif name in ("log_tick",) or col.type in (pa.duration("ns"),) or pa.types.is_timestamp(col.type):
                continue
            else:
                out[key][name].extend(col.to_pylist())
    res: dict[str, dict[str, Any]] = {}
    for key, cols in out.items():
        if "t" in cols:
            order = np.argsort(cols["t"], kind="stable")
            d: dict[str, Any] = {"t": np.asarray(cols["t"], dtype=np.int64)[order]}
            d.update({k: [v[i] for i in order] for k, v in cols.items() if k != "t" and len(v) == len(order)})
        else:
            d = dict(cols)
        res[key] = d
    return res


def n_blueprints(path: str | Path) -> int:
    """How many blueprint stores the file holds."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return len(RrdReader(str(path)).blueprints())
