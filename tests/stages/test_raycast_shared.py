"""MeshRaycaster.shared: one BVH for the stages of a chain, never a stale one."""

import numpy as np
import trimesh

from headprep.geometry.raycast import MeshRaycaster


def _mesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.array(m.vertices), np.array(m.faces, dtype=np.int64)
    return v, f


def test_shared_reuses_only_the_same_frozen_arrays():
    v, f = _mesh()
    v.setflags(write=False), f.setflags(write=False)
    a = MeshRaycaster.shared(v, f)
    assert MeshRaycaster.shared(v, f) is a
    # equal contents in other arrays, or writable arrays: a new caster each time
    v2 = v.copy()
    v2.setflags(write=False)
    assert MeshRaycaster.shared(v2, f) is not a
    w, g = _mesh()
    b = MeshRaycaster.shared(w, g)
    assert MeshRaycaster.shared(w, g) is not b
    w += 1.0  # a writable array may change: the next caster sees the new positions
    hit = MeshRaycaster.shared(w, g).cast(np.array([1.0, 1.0, 10.0]), np.array([[0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(hit.points[0, 2], w[:, 2].max(), rtol=0, atol=0.05)  # the top, moved up


def test_shared_casts_like_a_fresh_caster():
    v, f = _mesh()
    v.setflags(write=False), f.setflags(write=False)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    o = np.zeros(3)
    MeshRaycaster.shared(v, f)
    shared, fresh = MeshRaycaster.shared(v, f).cast(o, d), MeshRaycaster(v, f).cast(o, d)
    assert np.array_equal(shared.face_id, fresh.face_id)
    np.testing.assert_array_equal(shared.points, fresh.points)
