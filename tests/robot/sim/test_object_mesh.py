"""An object's mesh as a MuJoCo body: orientation, V-HACD pieces, the set's models/ folder, refusals."""

import numpy as np
import pytest

from clon.robot.sim.object_mesh import ObjectMeshError, parse_obj_parts, set_meshes, up_rotation


@pytest.mark.parametrize("up", ["+x", "-x", "+y", "-y", "+z", "-z"])
def test_up_rotation_is_proper_and_turns_the_named_axis_up(up):
    r = up_rotation(up)
    axis = np.zeros(3)
    axis["xyz".index(up[1])] = 1.0 if up[0] == "+" else -1.0
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)  # no mirrored mesh
    assert np.allclose(r @ axis, [0.0, 0.0, 1.0])


def test_an_unknown_up_axis_is_refused():
    with pytest.raises(ObjectMeshError, match="expected one of"):
        up_rotation("up")


def test_obj_parts_are_split_at_each_o_line():
    text = "o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\no b\nv 2 0 0\nv 3 0 0\nv 2 1 0\nv 2 0 1\nv 3 1 1\n"
    parts = parse_obj_parts(text)
    assert [len(p) for p in parts] == [4, 5] and parts[1][0].tolist() == [2.0, 0.0, 0.0]


def test_a_set_without_models_folder_is_refused_naming_the_fix(tmp_path):
    with pytest.raises(ObjectMeshError, match="no models/ folder.*clon onboard"):
        set_meshes(tmp_path)


def test_set_meshes_are_named_from_models_info(object_set):
    meshes = set_meshes(object_set)
    assert list(meshes) == ["brick", "ell"] and meshes["ell"].name == "obj_000002.ply"


def test_the_concave_ell_is_decomposed_into_pieces_that_cover_it(object_set):
    pytest.importorskip("pybullet", reason="V-HACD ships in the pybullet wheel")
    from clon.robot.sim.object_mesh import load_mesh_body

    body = load_mesh_body("ell", object_set / "models" / "obj_000002.ply", 0.001)
    assert len(body.parts) >= 2  # one hull would fill the L's inner corner
    pieces = np.vstack(body.parts)
    assert np.allclose(pieces.min(0), body.vertices.min(0), atol=0.003)
    assert np.allclose(pieces.max(0), body.vertices.max(0), atol=0.003)
    # the inner corner (the L's missing square) holds no piece's centre
    inner = np.array([0.035 - 0.024, 0.035 - 0.024])  # 70 mm arms centred: the empty square's middle, m
    assert all(np.linalg.norm(p.mean(0)[:2] - inner) > 0.01 for p in body.parts)
    assert body.volume_m3 == pytest.approx((2 * 70 * 22 - 22 * 22) * 30 * 1e-9, rel=1e-6)


def test_a_mesh_in_the_wrong_units_is_refused(object_set):
    from clon.robot.sim.object_mesh import load_mesh_body

    with pytest.raises(ObjectMeshError, match="expected 1 mm .. 1 m per side"):
        load_mesh_body("brick", object_set / "models" / "obj_000001.ply", 1.0)  # mm read as m


def test_hull_planes_hold_a_cubes_inside_and_leave_its_outside():
    from clon.robot.sim.object_mesh import inside_pieces

    cube = np.array([[x, y, z] for x in (0.0, 0.01) for y in (0.0, 0.01) for z in (0.0, 0.01)])
    q = np.array([[0.005, 0.005, 0.005], [0.0099, 0.0001, 0.005], [0.0101, 0.005, 0.005], [0.005, -0.001, 0.005]])
    assert inside_pieces(q, [cube]).tolist() == [True, True, False, False]


def _ply(path):
    import trimesh

    mesh = trimesh.load(str(path), process=False)
    return np.asarray(mesh.vertices, float) * 0.001, np.asarray(mesh.faces)


@pytest.mark.parametrize("closed", [True, False])  # ray crossings on a closed mesh, the winding number otherwise
def test_excess_fraction_is_nil_for_the_brick_and_the_missing_corner_for_one_hull_over_the_ell(object_set, closed):
    from clon.robot.sim.object_mesh import excess_fraction

    v, f = _ply(object_set / "models" / "obj_000001.ply")
    assert excess_fraction([v], v, f, closed) == 0.0
    v, f = _ply(object_set / "models" / "obj_000002.ply")
    # the L's hull: the 70 x 70 mm square less the 48 x 48 mm half-square beyond its inner corner
    hull, ell = 70 * 70 - 48 * 48 / 2, 2 * 70 * 22 - 22 * 22
    assert excess_fraction([v], v, f, closed) == pytest.approx((hull - ell) / hull, abs=0.05)


def test_the_mugs_pieces_leave_its_inside_free_and_the_ducks_pieces_are_v_hacds_own(tmp_path):
    pytest.importorskip("pybullet", reason="V-HACD and the sample meshes ship in the pybullet wheel")
    from clon.onboarding.sample_set import write_pybullet_sample
    from clon.robot.sim.object_mesh import convex_parts, inside_mesh, inside_pieces, load_mesh_body

    models = write_pybullet_sample(tmp_path / "models", ["duck", "mug"])
    mug = load_mesh_body("mug", models / "obj_000002.ply", 0.001)
    top = mug.vertices[mug.vertices[:, 2] > mug.vertices[:, 2].max() - 0.003]
    axis = (top[:, :2].min(0) + top[:, :2].max(0)) / 2  # the rim's centre (the handle is beside it)
    ring = lambda r: np.array([[axis[0] + r * np.cos(t), axis[1] + r * np.sin(t), 0.0]  # noqa: E731
                               for t in np.linspace(0, 2 * np.pi, 72, endpoint=False)])
    assert not inside_mesh(ring(0.028), mug.vertices, mug.faces, closed=False).any()  # the rendered inside
    assert not inside_pieces(ring(0.028), mug.parts).any()  # ... is free in the collision body too
    assert inside_pieces(ring(0.028), convex_parts(mug.vertices, mug.faces)).any()  # V-HACD's coarse pieces fill it
    assert inside_pieces(ring(0.037), mug.parts).all()  # the wall itself is solid
    duck = load_mesh_body("duck", models / "obj_000001.ply", 0.001, "+y")
    coarse = convex_parts(duck.vertices, duck.faces)
    assert len(duck.parts) == len(coarse) and all(np.array_equal(a, b) for a, b in zip(duck.parts, coarse))
