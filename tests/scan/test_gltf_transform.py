"""Issue 12, item 5 (part A): a glTF / GLB scan loads in the frame viewers show, with every
node's transform (rotation, non-unit scale, translation) baked into the vertices; UVs and
the texture survive, and OBJ loading is unchanged."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from headprep.scan.load import read_scan

# 90 degrees about x, uniform scale 2.5, then a translation (file units).
T = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
T[:3, :3] *= 2.5
T[:3, 3] = [10.0, -4.0, 0.5]


def _textured_sphere() -> trimesh.Trimesh:
    """A small icosphere with spherical UVs and a 16x8 checker PNG texture."""
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    v = mesh.vertices
    uv = np.stack(
        [np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi) + 0.5, np.arccos(np.clip(v[:, 2], -1, 1)) / np.pi], 1
    )
    img = np.zeros((8, 16, 3), np.uint8)
    img[::2, ::2] = (200, 40, 40)
    img[1::2, 1::2] = (40, 200, 40)
    mat = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(img))
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    return mesh


def _raw(path):
    """The geometry exactly as stored in the file (no node transform), via trimesh."""
    scene = trimesh.load(path, process=False)
    (geom,) = scene.geometry.values()
    return geom


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_node_transform_is_baked(tmp_path, suffix):
    scene = trimesh.Scene()
    scene.add_geometry(_textured_sphere(), node_name="head", geom_name="head", transform=T)
    path = tmp_path / f"scan{suffix}"
    if suffix == ".glb":
        scene.export(path)
    else:  # JSON + external buffer and image files next to it
        for name, data in scene.export(file_type="gltf").items():
            (tmp_path / name).write_bytes(data)
        path = tmp_path / "model.gltf"
    raw = _raw(path)
    # the file keeps the transform on the node, not in the geometry
    assert not np.allclose(raw.vertices, trimesh.transform_points(raw.vertices, T))
    scan = read_scan(path, unit="mm")
    want = trimesh.transform_points(np.asarray(raw.vertices, np.float64), T)
    np.testing.assert_allclose(scan.vertices, want, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(scan.faces, raw.faces)  # a proper rotation keeps the winding
    assert scan.uv is not None and scan.uv.shape == (len(scan.vertices), 2)
    np.testing.assert_allclose(scan.uv, raw.visual.uv, rtol=0, atol=1e-6)
    assert scan.texture is not None and scan.texture.shape == (8, 16, 3)
    assert not scan.warnings
    # in plain words: a unit sphere scaled to radius 2.5 and moved to the node's translation
    lo, hi = scan.vertices.min(0), scan.vertices.max(0)
    np.testing.assert_allclose(hi - lo, 5.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose((hi + lo) / 2, T[:3, 3], rtol=0, atol=1e-6)
    if suffix == ".gltf":  # the external files were read through the resolver and keyed
        side = {p.name for p in tmp_path.iterdir() if p.suffix != ".gltf"}
        assert {Path(f).name for f in scan.files[1:]} == side


def test_several_meshes_and_instances_concatenate_in_their_frames(tmp_path):
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    shift = trimesh.transformations.translation_matrix([0, 3, 0])
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", geom_name="a", transform=T)
    scene.add_geometry(b, node_name="b1", geom_name="b")
    scene.add_geometry(b, node_name="b2", geom_name="b", transform=shift)  # b instanced twice
    path = tmp_path / "multi.glb"
    scene.export(path)
    loaded = trimesh.load(path, process=False)
    raw = {name: np.asarray(g.vertices, np.float64) for name, g in loaded.geometry.items()}
    scan = read_scan(path)
    assert len(scan.vertices) == len(raw["a"]) + 2 * len(raw["b"])
    expect = np.concatenate(
        [trimesh.transform_points(raw["a"], T), raw["b"], trimesh.transform_points(raw["b"], shift)]
    )
    # the same points, in the loader's order (scene.geometry order, one copy per instance)
    got = scan.vertices[np.lexsort(scan.vertices.T)]
    np.testing.assert_allclose(got, expect[np.lexsort(expect.T)], rtol=0, atol=1e-6)


def test_obj_loads_as_before(tmp_path):
    mesh = _textured_sphere()
    mesh.apply_transform(T)
    mesh.export(tmp_path / "s.obj")
    scan = read_scan(tmp_path / "s.obj")
    ref = trimesh.load(tmp_path / "s.obj", process=False)
    assert isinstance(ref, trimesh.Trimesh)
    np.testing.assert_array_equal(scan.vertices, np.asarray(ref.vertices, np.float64))
    np.testing.assert_array_equal(scan.faces, ref.faces)
    np.testing.assert_array_equal(scan.uv, ref.visual.uv)
    assert scan.texture is not None and scan.texture.shape == (8, 16, 3)
