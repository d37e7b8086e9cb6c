"""Many rerun scalar entities on one time index, sent in one call.

``rec.send_columns`` costs ~200 µs of CPU per call whatever the row count (rerun's Python-side
wrappers dominate), and a batch of the daemon's view has ~20 scalar entities. One Arrow record
batch whose columns name their entities (``rerun:entity_path`` field metadata, the same
metadata ``rr.Scalars.columns`` produces) goes through ``send_record_batch`` as one call and
still becomes one chunk per entity: 2.6× less CPU in the rerun logger process
(README.md § Live inspection in rerun, "Cost, measured"), so it competes less with the loop.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import ArrayLike

#: what ``rr.Scalars.columns`` puts on its column (rerun-sdk 0.41)
_SCALARS = {b"rerun:component": b"Scalars:scalars", b"rerun:archetype": b"rerun.archetypes.Scalars",
            b"rerun:component_type": b"rerun.components.Scalar", b"rerun:kind": b"data"}
_LIST = pa.list_(pa.float64())


class ScalarColumns:
    """Collects ``(entity, values)`` for N rows on one timeline; :meth:`send` logs them all.

    :param timeline: the duration timeline's name; times are given in µs.
    """

    def __init__(self, timeline: str) -> None:
        self.timeline = timeline
        self._fields: list[pa.Field] = []
        self._cols: list[pa.Array] = []

    def add(self, path: str, values: ArrayLike) -> None:
        """One entity's scalars: (N,) or (N, k) values (k series, as ``rr.Scalars.columns``)."""
        v = np.asarray(values, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        n, k = v.shape
        offsets = pa.array(np.arange(0, n * k + 1, k, dtype=np.int32))
        ent = path if path.startswith("/") else "/" + path
        self._fields.append(pa.field(f"{ent}:Scalars:scalars", _LIST,
                                     metadata={**_SCALARS, b"rerun:entity_path": ent.encode()}))
        self._cols.append(pa.ListArray.from_arrays(offsets, pa.array(np.ascontiguousarray(v).ravel())))

    def send(self, rec: rr.RecordingStream, t_us: ArrayLike) -> None:
        """Log everything added at the board times ``t_us`` (N,), µs; then start empty."""
        if not self._cols:
            return
        t = pa.array(np.asarray(t_us, dtype=np.int64) * 1000, type=pa.duration("ns"))
        index = pa.field(self.timeline, pa.duration("ns"),
                         metadata={b"rerun:index_name": self.timeline.encode(), b"rerun:kind": b"index"})
        batch = pa.RecordBatch.from_arrays([t, *self._cols], schema=pa.schema([index, *self._fields]))
        self._fields, self._cols = [], []
        rec.send_record_batch(batch, index=self.timeline)
