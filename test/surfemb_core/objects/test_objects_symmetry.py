"""Symmetry transforms: BOP rule of combination, validity on meshes that have the symmetry."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from surfemb_core.errors import ConfigError, MalformedFileError
from surfemb_core.geometry.rotations import rotation_about_axis
from surfemb_core.objects import Symmetries, make_object


def _flip_z():
    m = np.eye(4)
    m[0, 0] = m[1, 1] = -1.0  # 180 deg about z
    return m


def test_no_symmetry_is_identity():
    T = Symmetries.from_info({"diameter": 3.0}).transforms()
    assert T.shape == (1, 4, 4) and np.allclose(T[0], np.eye(4))


def test_discrete_only():
    info = {"symmetries_discrete": [_flip_z().reshape(-1).tolist()]}
    T = Symmetries.from_info(info).transforms()
    assert T.shape == (2, 4, 4)
    assert np.allclose(T[0], np.eye(4)) and np.allclose(T[1], _flip_z())


def test_continuous_steps_and_offset():
    info = {"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [10.0, 0, 0]}]}
    sym = Symmetries.from_info(info)
    T = sym.transforms(continuous_step_deg=10.0)
    assert T.shape == (36, 4, 4)
    assert np.allclose(T[0], np.eye(4))
    # every transform fixes the axis line x = 10, y = 0
    line = np.array([[10.0, 0.0, -5.0, 1.0], [10.0, 0.0, 7.0, 1.0]])
    for t in T:
        assert np.allclose(line @ t.T, line)
    # the angles are i * 10 deg
    angles = np.degrees(np.arctan2(T[:, 1, 0], T[:, 0, 0])) % 360
    assert np.allclose(np.sort(angles), np.arange(0, 360, 10.0))
    # a step that does not divide 360 is rounded down to one that does
    assert sym.transforms(continuous_step_deg=7.0).shape == (52, 4, 4)


def test_discrete_times_continuous_as_bop_toolkit():
    """BOP's rule: for each discrete D (identity first) and continuous C: S = C @ D."""
    D = _flip_z()
    D[:3, :3] = rotation_about_axis([1.0, 0.0, 0.0], np.pi)  # 180 deg about x (flips z)
    D[:3, 3] = [0.0, 0.0, 4.0]
    info = {
        "symmetries_discrete": [D.reshape(-1).tolist()],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    T = Symmetries.from_info(info).transforms(continuous_step_deg=90.0)
    assert T.shape == (8, 4, 4)
    C1 = np.eye(4)
    C1[:3, :3] = rotation_about_axis([0, 0, 1], np.pi / 2)
    assert np.allclose(T[1], C1)
    assert np.allclose(T[4], D) and np.allclose(T[5], C1 @ D)


def test_transforms_map_a_symmetric_mesh_onto_itself():
    mesh = trimesh.creation.cylinder(radius=20.0, height=50.0, sections=36)
    info = {
        "symmetries_discrete": [np.diag([1.0, -1.0, -1.0, 1.0]).reshape(-1).tolist()],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }
    obj = make_object(mesh, 1, info=info)
    v = np.asarray(mesh.vertices)
    tree = cKDTree(v)
    for T in obj.symmetries.transforms(continuous_step_deg=10.0):
        d, _ = tree.query(v @ T[:3, :3].T + T[:3, 3])
        assert d.max() < 1e-6


def test_bad_entries():
    with pytest.raises(MalformedFileError, match=r"symmetries_discrete\[0\]"):
        Symmetries.from_info({"symmetries_discrete": [[1, 0, 0]]}, "x.json")
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(MalformedFileError, match="orthonormal"):
        Symmetries.from_info({"symmetries_discrete": [bad.reshape(-1).tolist()]})
    with pytest.raises(MalformedFileError, match=r"symmetries_continuous\[0\]"):
        Symmetries.from_info({"symmetries_continuous": [{"axis": [0, 0, 0]}]})
    with pytest.raises(ConfigError):
        Symmetries().transforms(continuous_step_deg=0.0)


def test_info_roundtrip():
    info = {
        "symmetries_discrete": [_flip_z().reshape(-1).tolist()],
        "symmetries_continuous": [{"axis": [0.0, 1.0, 0.0], "offset": [0.0, 0.0, 3.0]}],
    }
    again = Symmetries.from_info(Symmetries.from_info(info).to_info())
    assert np.allclose(again.transforms(30.0), Symmetries.from_info(info).transforms(30.0))


def _toolkit_get_symmetry_transformations(model_info, max_sym_disc_step):
    """The toolkit's rule, written out independently (test/surfemb_core/eval/
    toolkit_reference.py), as (N, 4, 4) matrices."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
    from toolkit_reference import symmetry_array

    return symmetry_array(model_info, max_sym_disc_step)


@pytest.mark.parametrize("step", [0.01, 0.05, 0.3])
def test_discretisation_equals_the_toolkit_rule(step):
    """One discretisation, the toolkit's: i from 0, n = ceil(pi / step), T = C @ D."""
    from surfemb_core.eval.symmetry import object_symmetry_transforms, symmetries_from_info
    from surfemb_core.objects.symmetry import bop_symmetry_transforms

    D = np.eye(4)
    D[:3, :3] = rotation_about_axis([1.0, 0.0, 0.0], np.pi)
    D[:3, 3] = [0.0, 0.0, 4.0]
    info = {"symmetries_discrete": [D.reshape(-1).tolist()],
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1.0, 2.0, 0.0]},
                                      {"axis": [0.0, 0.6, 0.8], "offset": [0.0, 0.0, 3.0]}]}
    ref = _toolkit_get_symmetry_transformations(info, step)
    n = int(np.ceil(np.pi / step))
    assert ref.shape == (2 * 2 * n, 4, 4)
    ours = bop_symmetry_transforms(info["symmetries_discrete"], info["symmetries_continuous"],
                                   step)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(symmetries_from_info(info, step), ref, rtol=0, atol=1e-12)
    sym = Symmetries.from_info(info)
    np.testing.assert_allclose(sym.transforms(max_sym_disc_step=step), ref, rtol=0, atol=1e-12)
    obj = type("Obj", (), {"symmetries": sym})()
    np.testing.assert_allclose(object_symmetry_transforms(obj, step), ref, rtol=0, atol=1e-12)
    assert np.allclose(ours[0], np.eye(4))


def test_default_is_the_bop19_set():
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    T = Symmetries.from_info(info).transforms()
    assert T.shape == (315, 4, 4)                          # ceil(pi / 0.01)
    np.testing.assert_allclose(T, _toolkit_get_symmetry_transformations(info, 0.01), atol=1e-12)
    with pytest.raises(ConfigError):
        Symmetries().transforms(continuous_step_deg=5.0, max_sym_disc_step=0.01)
    with pytest.raises(ConfigError):
        Symmetries().transforms(max_sym_disc_step=0.0)
