"""Range model (eq. 2-3) and its analytic Jacobian (eq. 3-1, 3-2, 3-12, left perturbation)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uwb_relpose import Layout, predict_ranges, ranges_and_jacobian
from uwb_relpose.core import geometry

# Central differences with step H: truncation error ~ H^2 |f'''| / 6 ~ 1e-12 (|f'''| is O(1)
# per m^-2 at these lever arms), rounding ~ eps |f| / H ~ 2e-16 * 30 m / 1e-6 ~ 6e-9. The
# analytic Jacobian must agree with them to 1e-7 (entries are O(1): unit vectors, lever arms).
H = 1e-6
FD_TOL = 1e-7


def _irregular_layout():
    tags = np.array([[1.6, 0.1, 0.0], [-1.0, 1.4, 0.3], [-0.9, -1.5, -0.2], [0.2, 0.0, 1.2]])
    anchors = np.array([[1.5, 0.0, 0.0], [-0.9, 1.6, 0.2], [-1.1, -1.3, 0.0],
                        [0.2, 0.1, 2.2], [0.5, -0.4, 1.0]])
    return Layout([f't{i}' for i in range(4)], tags, [f'a{j}' for j in range(5)], anchors)


def _random_poses(k, seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-15.0, 15.0, (k, 3))
    # Uniform on SO(3): large rotations (angles up to pi) are the common case.
    rot = Rotation.random(k, random_state=seed).as_matrix()
    return pos, rot


@pytest.mark.parametrize('layout_name', ['paper', 'irregular'])
def test_jacobian_matches_finite_differences_of_a_left_perturbation(layout_name, paper_layout):
    lay = paper_layout if layout_name == 'paper' else _irregular_layout()
    pos, rot = _random_poses(25, seed=1)
    rot[0] = geometry.so3_exp(np.array([0.0, np.pi - 1e-4, 0.0]))       # close to a half turn
    f, jac = ranges_and_jacobian(lay.tags, lay.anchors, pos, rot)
    eye = np.eye(3)
    for a in range(3):
        plus = predict_ranges(lay.tags, lay.anchors, pos + H * eye[a], rot)
        minus = predict_ranges(lay.tags, lay.anchors, pos - H * eye[a], rot)
        assert np.abs((plus - minus) / (2 * H) - jac[..., a]).max() < FD_TOL
        # Rotation: C = exp([dtheta]x) C_hat, the host-frame (left) error of doc/design.md.
        plus = predict_ranges(lay.tags, lay.anchors, pos, geometry.so3_exp(H * eye[a]) @ rot)
        minus = predict_ranges(lay.tags, lay.anchors, pos, geometry.so3_exp(-H * eye[a]) @ rot)
        assert np.abs((plus - minus) / (2 * H) - jac[..., 3 + a]).max() < FD_TOL


def test_jacobian_is_not_that_of_a_right_perturbation(paper_layout):
    # Guards the convention: at a large rotation the body-frame (right) derivative differs.
    lay = paper_layout
    pos = np.array([8.0, -3.0, 1.0])
    rot = geometry.so3_exp(np.array([0.9, -1.2, 2.0]))
    _, jac = ranges_and_jacobian(lay.tags, lay.anchors, pos, rot)
    e = np.eye(3)[2]
    plus = predict_ranges(lay.tags, lay.anchors, pos, rot @ geometry.so3_exp(H * e))
    minus = predict_ranges(lay.tags, lay.anchors, pos, rot @ geometry.so3_exp(-H * e))
    right = (plus - minus) / (2 * H)
    assert np.abs(right - jac[..., 5]).max() > 0.1


def test_predicted_ranges_are_tag_anchor_distances(paper_layout):
    lay = paper_layout
    pos = np.array([10.0, 2.0, -1.0])
    rot = geometry.so3_exp(np.array([0.3, 2.5, -0.4]))
    f = predict_ranges(lay.tags, lay.anchors, pos, rot)
    assert f.shape == (lay.m, lay.n)
    for i in range(lay.m):
        for j in range(lay.n):
            d = np.linalg.norm(pos + rot @ lay.tags[i] - lay.anchors[j])
            assert f[i, j] == pytest.approx(d, rel=1e-14)


def test_ranges_and_jacobian_returns_the_same_ranges_as_predict_ranges(paper_layout):
    pos, rot = _random_poses(10, seed=2)
    f, _ = ranges_and_jacobian(paper_layout.tags, paper_layout.anchors, pos, rot)
    assert np.allclose(f, predict_ranges(paper_layout.tags, paper_layout.anchors, pos, rot),
                       rtol=1e-14, atol=0.0)


def test_jacobian_rows_are_unit_direction_and_lever_arm_cross_product(paper_layout):
    # Row (i, j) = [u_ij^T, (C p_i x u_ij)^T], u_ij the unit vector of eq. 3-2.
    lay = paper_layout
    pos, rot = _random_poses(5, seed=3)
    _, jac = ranges_and_jacobian(lay.tags, lay.anchors, pos, rot)
    u = jac[..., :3]
    assert np.allclose(np.linalg.norm(u, axis=-1), 1.0, atol=1e-14)
    lever = np.einsum('kab,mb->kma', rot, lay.tags)[:, :, None, :]
    assert np.allclose(jac[..., 3:], np.cross(np.broadcast_to(lever, u.shape), u), atol=1e-13)


def test_model_vectorises_over_arbitrary_leading_axes(paper_layout):
    lay = paper_layout
    pos, rot = _random_poses(12, seed=4)
    f, jac = ranges_and_jacobian(lay.tags, lay.anchors, pos.reshape(3, 4, 3),
                                 rot.reshape(3, 4, 3, 3))
    assert f.shape == (3, 4, lay.m, lay.n) and jac.shape == (3, 4, lay.m, lay.n, 6)
    f1, jac1 = ranges_and_jacobian(lay.tags, lay.anchors, pos[7], rot[7])
    assert np.array_equal(f[1, 3], f1) and np.allclose(jac[1, 3], jac1, atol=1e-15)
