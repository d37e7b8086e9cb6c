"""Many rerun entities on one time index, sent in one call.

``rec.send_columns`` costs a fixed amount of CPU per call whatever the row count (rerun's
Python-side wrappers, ``rr.<Archetype>.columns`` and ``send_columns``, dominate), and a batch of
the daemon's view has about 25 entities. One Arrow record batch whose columns name their entities
(``rerun:entity_path`` field metadata, the same metadata ``rr.<Archetype>.columns`` produces)
goes through ``send_record_batch`` as one call and still becomes one chunk per entity. The
arrays are built here straight from numpy, with the Arrow types rerun's own archetypes give
(read from them once, so they cannot drift from the pinned rerun-sdk); the tests check that
each column equals what ``rr.<Archetype>.columns`` makes of the same data.

This is what the rerun logger process spends its CPU on, and that CPU competes with the 1 kHz
loop on a small machine (its cost to the loop: ``tools/bench_rerun.py``, docs/benchmarks.md).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pyarrow as pa
import rerun as rr
from numpy.typing import ArrayLike, NDArray


@cache
def _list_type(archetype: str, component: str) -> pa.DataType:
    """The Arrow type of one row's list of a component, as rerun's archetype makes it."""
    z2, z3 = np.zeros((1, 2)), np.zeros((1, 3))
    made = {
        ("Scalars", "scalars"): lambda: rr.Scalars.columns(scalars=np.zeros(1)),
        ("Transform3D", "translation"): lambda: rr.Transform3D.columns(translation=z3),
        ("Transform3D", "mat3x3"): lambda: rr.Transform3D.columns(mat3x3=np.eye(3)[None]),
        ("LineStrips2D", "strips"): lambda: rr.LineStrips2D.columns(strips=np.zeros((1, 2, 2))),
        ("LineStrips2D", "colors"): lambda: rr.LineStrips2D.columns(
            strips=np.zeros((1, 2, 2)), colors=np.zeros((1, 4), np.uint8)),
        ("LineStrips2D", "radii"): lambda: rr.LineStrips2D.columns(
            strips=np.zeros((1, 2, 2)), radii=np.ones(1)),
        ("Points2D", "positions"): lambda: rr.Points2D.columns(positions=z2),
        ("Points2D", "colors"): lambda: rr.Points2D.columns(positions=z2,
                                                             colors=np.zeros((1, 4), np.uint8)),
        ("Points2D", "radii"): lambda: rr.Points2D.columns(positions=z2, radii=np.ones(1)),
    }[(archetype, component)]()
    for col in made:
        d = col.component_descriptor()
        if d.component == f"{archetype}:{component}":
            return col.as_arrow_array().type
    raise KeyError(f"{archetype}:{component}")   # pragma: no cover - rerun changed its API


#: rerun's component type name of each (archetype, component) used here
_COMPONENT_TYPE = {
    ("Scalars", "scalars"): "Scalar", ("Transform3D", "translation"): "Translation3D",
    ("Transform3D", "mat3x3"): "TransformMat3x3", ("LineStrips2D", "strips"): "LineStrip2D",
    ("LineStrips2D", "colors"): "Color", ("LineStrips2D", "radii"): "Radius",
    ("Points2D", "positions"): "Position2D", ("Points2D", "colors"): "Color",
    ("Points2D", "radii"): "Radius",
}


def _offsets(counts: ArrayLike) -> pa.Array:
    """List offsets of rows with ``counts`` items each."""
    c = np.asarray(counts)
    o = np.zeros(len(c) + 1, dtype=np.int32)
    np.cumsum(c, out=o[1:])
    return pa.array(o)


def _every(n: int, k: int = 1) -> pa.Array:
    """List offsets of n rows of k items each."""
    return pa.array(np.arange(0, n * k + 1, k, dtype=np.int32))


def _fixed(flat: NDArray[np.float64], k: int, item: pa.DataType) -> pa.Array:
    """(n*k,) floats as n fixed-size lists of k (float32, rerun's storage)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.astype(np.float32)), type=item)


def rgba_u32(rgba: ArrayLike) -> NDArray[np.uint32]:
    """(n, 4) or (n, 3) uint8 colours as rerun's packed 0xRRGGBBAA (opaque without alpha)."""
    c = np.asarray(rgba, dtype=np.uint32)
    a = c[:, 3] if c.shape[1] == 4 else np.uint32(255)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | a


class EntityColumns:
    """Collects components of several entities for N rows on one timeline; :meth:`send` logs
    them all in one ``send_record_batch``.

    Every ``add`` gives N rows. Per-row lists have their lengths in ``counts`` ((N,) ints);
    a component given once per row (a radius, a colour) applies to all of that row's
    instances, as with ``rr.<Archetype>.columns`` (rerun repeats the last value).

    :param timeline: the duration timeline's name; times are given in µs.
    """

    def __init__(self, timeline: str) -> None:
        self.timeline = timeline
        self._fields: list[pa.Field] = []
        self._cols: list[pa.Array] = []

    def __len__(self) -> int:
        return len(self._cols)

    def _add(self, path: str, archetype: str, component: str, offsets: pa.Array,
             values: pa.Array) -> None:
        ent = path if path.startswith("/") else "/" + path
        typ = _list_type(archetype, component)
        meta = {b"rerun:component": f"{archetype}:{component}".encode(),
                b"rerun:archetype": f"rerun.archetypes.{archetype}".encode(),
                b"rerun:component_type":
                    f"rerun.components.{_COMPONENT_TYPE[archetype, component]}".encode(),
                b"rerun:kind": b"data", b"rerun:entity_path": ent.encode()}
        self._fields.append(pa.field(f"{ent}:{archetype}:{component}", typ, metadata=meta))
        self._cols.append(pa.ListArray.from_arrays(offsets, values, type=typ))

    def scalars(self, path: str, values: ArrayLike) -> None:
        """One entity's scalars: (N,) or (N, k) values (k series, as ``rr.Scalars.columns``)."""
        v = np.asarray(values, dtype=np.float64)
        if v.ndim == 1:
            v = v[:, None]
        n, k = v.shape
        self._add(path, "Scalars", "scalars", _every(n, k),
                  pa.array(np.ascontiguousarray(v).ravel()))

    def translations(self, path: str, xy: ArrayLike) -> None:
        """A Transform3D translation per row in the plane: (N, 2), mm (z = 0)."""
        p = np.asarray(xy, dtype=np.float64)
        flat = np.column_stack([p, np.zeros(len(p))]).ravel()
        item = _list_type("Transform3D", "translation").value_type
        self._add(path, "Transform3D", "translation", _every(len(p)),
                  _fixed(flat, 3, item))

    def mat3x3(self, path: str, mats: ArrayLike) -> None:
        """A Transform3D 3×3 matrix per row: (N, 3, 3), row-major as numpy has it (rerun stores
        it column-major)."""
        m = np.asarray(mats, dtype=np.float64)
        flat = np.ascontiguousarray(np.transpose(m, (0, 2, 1))).ravel()
        item = _list_type("Transform3D", "mat3x3").value_type
        self._add(path, "Transform3D", "mat3x3", _every(len(m)), _fixed(flat, 9, item))

    def segments(self, path: str, segs: ArrayLike, counts: ArrayLike) -> None:
        """LineStrips2D of two points each: (S, 2, 2) segments, ``counts[i]`` of them in row i."""
        s = np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)
        strip = _list_type("LineStrips2D", "strips").value_type    # list<fixed_size_list[2]>
        pts = _fixed(s.ravel(), 2, strip.value_type)
        strips = pa.ListArray.from_arrays(_every(len(s), 2), pts, type=strip)
        self._add(path, "LineStrips2D", "strips", _offsets(counts), strips)

    def points(self, path: str, pts: ArrayLike, counts: ArrayLike) -> None:
        """Points2D positions: (P, 2), ``counts[i]`` of them in row i."""
        p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        item = _list_type("Points2D", "positions").value_type
        self._add(path, "Points2D", "positions", _offsets(counts),
                  _fixed(p.ravel(), 2, item))

    def colors(self, path: str, archetype: str, rgba: ArrayLike, counts: ArrayLike) -> None:
        """Colours of ``archetype``'s instances: (C, 4) or (C, 3) uint8, ``counts[i]`` in row i."""
        self._add(path, archetype, "colors", _offsets(counts),
                  pa.array(rgba_u32(rgba), type=pa.uint32()))

    def radii(self, path: str, archetype: str, r: ArrayLike, counts: ArrayLike) -> None:
        """Radii of ``archetype``'s instances, mm (negative: UI points), ``counts[i]`` in row i."""
        self._add(path, archetype, "radii", _offsets(counts),
                  pa.array(np.asarray(r, dtype=np.float32)))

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
