"""EntityColumns builds rerun's Arrow columns by hand (the logger process's fast path): each
column must be exactly what rerun's own archetype API makes of the same data, or the viewer
would draw something else (or nothing)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from psn_daemon.viz.columns import EntityColumns, rgba_u32

rng = np.random.default_rng(7)


def _by_component(cols: object) -> dict[str, pa.Array]:
    return {c.component_descriptor().component: c.as_arrow_array() for c in cols}


def _mine(ec: EntityColumns) -> dict[tuple[str, str], tuple[pa.Field, pa.Array]]:
    out = {}
    for f, c in zip(ec._fields, ec._cols, strict=True):
        ent, comp = f.name.split(":", 1)
        out[ent, comp] = (f, c)
    return out


def _check(got: tuple[pa.Field, pa.Array], want: pa.Array, entity: str, archetype: str) -> None:
    field, col = got
    assert col.type == want.type
    assert col.equals(want)
    assert field.metadata[b"rerun:entity_path"] == entity.encode()
    assert field.metadata[b"rerun:archetype"] == f"rerun.archetypes.{archetype}".encode()


def test_each_column_equals_rerun_archetype_columns() -> None:
    ec = EntityColumns("board_time")
    v = rng.normal(size=(4, 3))
    ec.scalars("a", v)
    xy = rng.normal(size=(4, 2))
    ec.translations("/b", xy)
    mats = rng.normal(size=(4, 3, 3))          # not symmetric: a transposed layout would show
    ec.mat3x3("/c", mats)
    segs, counts = rng.normal(size=(7, 2, 2)), [1, 2, 0, 4]
    rgba = np.column_stack([np.tile((10, 20, 30), (7, 1)), rng.integers(0, 255, 7)]).astype(np.uint8)
    ec.segments("/d", segs, counts)
    ec.colors("/d", "LineStrips2D", rgba, counts)
    ec.radii("/d", "LineStrips2D", np.full(7, 0.5), counts)
    pts, pc = rng.normal(size=(5, 2)), [2, 0, 1, 2]
    ec.points("/e", pts, pc)
    ec.colors("/e", "Points2D", np.tile((1, 2, 3), (5, 1)), pc)
    ec.radii("/e", "Points2D", np.full(5, 1.2), pc)
    got = _mine(ec)
    assert len(got) == len(ec) == 9

    _check(got["/a", "Scalars:scalars"], _by_component(rr.Scalars.columns(scalars=v))["Scalars:scalars"],
           "/a", "Scalars")
    tr = _by_component(rr.Transform3D.columns(translation=np.column_stack([xy, np.zeros(4)])))
    _check(got["/b", "Transform3D:translation"], tr["Transform3D:translation"], "/b", "Transform3D")
    m = _by_component(rr.Transform3D.columns(mat3x3=mats))
    _check(got["/c", "Transform3D:mat3x3"], m["Transform3D:mat3x3"], "/c", "Transform3D")
    ls = _by_component(rr.LineStrips2D.columns(strips=segs, colors=rgba, radii=np.full(7, 0.5))
                       .partition(counts))
    for comp in ("strips", "colors", "radii"):
        _check(got["/d", f"LineStrips2D:{comp}"], ls[f"LineStrips2D:{comp}"], "/d", "LineStrips2D")
    p = _by_component(rr.Points2D.columns(positions=pts, colors=np.tile((1, 2, 3), (5, 1)).astype(np.uint8),
                                          radii=np.full(5, 1.2)).partition(pc))
    for comp in ("positions", "colors", "radii"):
        _check(got["/e", f"Points2D:{comp}"], p[f"Points2D:{comp}"], "/e", "Points2D")


def test_one_call_becomes_one_chunk_per_entity(tmp_path) -> None:
    rec = rr.RecordingStream("psn-test", recording_id="cols")
    path = tmp_path / "c.rrd"
    rec.save(str(path))
    ec = EntityColumns("board_time")
    ec.scalars("/s/x", [1.0, 2.0, 3.0])
    ec.translations("/g/est", [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    ec.send(rec, [1000, 2000, 3000])
    assert len(ec) == 0                           # empty again after send
    ec.send(rec, [4000])                          # nothing added: nothing sent
    rec.flush()
    rec.disconnect()
    from psn_daemon.viz.rrd_read import read_rrd

    d = read_rrd(path, "board_time")
    assert d["/s/x"]["t"].tolist() == [1_000_000, 2_000_000, 3_000_000]      # ns
    assert np.array(d["/s/x"]["Scalars:scalars"])[:, 0].tolist() == [1.0, 2.0, 3.0]
    assert np.array(d["/g/est"]["Transform3D:translation"])[:, 0].tolist() == \
        [[1.0, 2.0, 0.0], [3.0, 4.0, 0.0], [5.0, 6.0, 0.0]]
    assert d["/g/est"]["t"].tolist() == [1_000_000, 2_000_000, 3_000_000]


def test_rgba_packing() -> None:
    assert rgba_u32([[1, 2, 3, 4]]).tolist() == [0x01020304]
    assert rgba_u32([[255, 0, 16]]).tolist() == [0xFF0010FF]    # opaque without alpha


def test_unknown_component_is_refused() -> None:
    with pytest.raises(KeyError):
        EntityColumns("t")._add("/x", "Boxes2D", "sizes", pa.array([0, 1], pa.int32()),
                                pa.array([1.0]))
