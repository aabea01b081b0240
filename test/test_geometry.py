"""Rotation algebra and simplex geometry (uwb_relpose.core.geometry)."""

from itertools import combinations

from conftest import rodrigues
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uwb_relpose.core import geometry

# Exact-arithmetic identities are checked to 1e-12: a few dozen rounding errors of 1e-16 on
# O(1) quantities, with a wide margin.
EXACT = 1e-12


def _random_rotvecs(rng, k, max_angle=np.pi):
    axis = rng.standard_normal((k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0.0, max_angle, (k, 1))


def test_skew_matrix_applies_the_cross_product():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((2, 20, 3))
    assert np.allclose(np.einsum('kij,kj->ki', geometry.skew(a), b), np.cross(a, b),
                       atol=EXACT)
    assert np.allclose(geometry.skew(a), -np.swapaxes(geometry.skew(a), -1, -2))


def test_so3_exp_is_a_proper_rotation_matching_rodrigues():
    rng = np.random.default_rng(1)
    phi = _random_rotvecs(rng, 50)
    rot = geometry.so3_exp(phi)
    assert np.allclose(rot @ np.swapaxes(rot, 1, 2), np.eye(3), atol=EXACT)
    assert np.allclose(np.linalg.det(rot), 1.0, atol=EXACT)
    # Rodrigues: exp([phi]x) = I + sin(a) K + (1 - cos a) K^2 with K the unit-axis skew.
    ang = np.linalg.norm(phi, axis=1)[:, None, None]
    k = geometry.skew(phi / ang[..., 0])
    rodrigues = np.eye(3) + np.sin(ang) * k + (1.0 - np.cos(ang)) * (k @ k)
    assert np.allclose(rot, rodrigues, atol=EXACT)


def test_so3_exp_log_round_trip_over_all_angles():
    rng = np.random.default_rng(2)
    phi = _random_rotvecs(rng, 500, max_angle=np.pi - 1e-3)
    assert np.allclose(geometry.so3_log(geometry.so3_exp(phi)), phi, atol=EXACT)


@pytest.mark.parametrize('angle', [0.0, 1e-14, 1e-10, 1e-7, 1e-4])
def test_so3_log_is_accurate_near_zero(angle):
    # Near 0 the log must not lose relative precision (no 1 - cos cancellation): 1e-9 relative.
    phi = angle * np.array([0.48, -0.6, 0.64])
    back = geometry.so3_log(geometry.so3_exp(phi))
    assert np.allclose(back, phi, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize('gap', [1e-3, 1e-6, 1e-9])
def test_so3_log_is_accurate_near_pi(gap):
    # The angle from the trace loses precision near pi (cos is flat there); a quaternion-based
    # log keeps it at rounding level, so 1e-9 absolute is a fair bound.
    axis = np.array([0.36, 0.48, -0.8])
    phi = (np.pi - gap) * axis
    back = geometry.so3_log(geometry.so3_exp(phi))
    assert np.allclose(back, phi, atol=1e-9)


def test_so3_log_at_exactly_pi_returns_a_vector_of_length_pi_on_the_axis():
    axis = np.array([0.0, 0.6, 0.8])
    rot = geometry.so3_exp(np.pi * axis)
    back = geometry.so3_log(rot)
    assert np.linalg.norm(back) == pytest.approx(np.pi, abs=1e-9)
    assert abs(abs(back @ axis) - np.pi) < 1e-9          # +axis or -axis: the same rotation
    assert np.allclose(geometry.so3_exp(back), rot, atol=EXACT)


def test_so3_exp_and_log_vectorise_over_leading_axes():
    rng = np.random.default_rng(3)
    phi = _random_rotvecs(rng, 24, max_angle=3.0).reshape(2, 3, 4, 3)
    rot = geometry.so3_exp(phi)
    assert rot.shape == (2, 3, 4, 3, 3)
    assert np.allclose(rot[1, 2, 3], geometry.so3_exp(phi[1, 2, 3]), atol=EXACT)
    assert geometry.so3_log(rot).shape == phi.shape


def test_quaternion_is_x_y_z_w_with_w_last():
    # A quarter turn about z: (x, y, z, w) = (0, 0, sin 45deg, cos 45deg).
    rot = geometry.so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(geometry.rotation_to_quaternion(rot),
                       [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=EXACT)
    ang = 0.7
    rot = geometry.so3_exp(np.array([ang, 0.0, 0.0]))
    assert np.allclose(geometry.rotation_to_quaternion(rot),
                       [np.sin(ang / 2), 0.0, 0.0, np.cos(ang / 2)], atol=EXACT)


def test_quaternion_rotates_vectors_as_hamilton_q_v_q_conjugate():
    # Pins the Hamilton product convention (that of ROS / tf2 / Eigen), not JPL.
    def hamilton(a, b):
        (ax, ay, az, aw), (bx, by, bz, bw) = a, b
        return np.array([aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw,
                         aw * bw - ax * bx - ay * by - az * bz])

    rng = np.random.default_rng(4)
    for phi in _random_rotvecs(rng, 10):
        rot = geometry.so3_exp(phi)
        q = geometry.rotation_to_quaternion(rot)
        v = rng.standard_normal(3)
        qc = q * np.array([-1.0, -1.0, -1.0, 1.0])
        rotated = hamilton(hamilton(q, np.append(v, 0.0)), qc)
        assert np.allclose(rotated[:3], rot @ v, atol=EXACT)


def test_quaternion_has_non_negative_w_and_round_trips():
    rng = np.random.default_rng(5)
    rot = geometry.so3_exp(_random_rotvecs(rng, 200))
    q = geometry.rotation_to_quaternion(rot)
    assert q.shape == (200, 4)
    assert np.all(q[:, 3] >= 0.0)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=EXACT)
    assert np.allclose(geometry.quaternion_to_rotation(q), rot, atol=EXACT)
    # -q is the same rotation; a non-unit quaternion is normalised.
    assert np.allclose(geometry.quaternion_to_rotation(-3.0 * q), rot, atol=EXACT)


@pytest.mark.parametrize('bad', [[0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0],
                                 [np.inf, 0.0, 0.0, 1.0]])
def test_quaternion_to_rotation_rejects_zero_or_non_finite(bad):
    with pytest.raises(ValueError, match='^quaternion:'):
        geometry.quaternion_to_rotation(np.array(bad))


def test_orthonormalize_projects_onto_the_nearest_proper_rotation():
    rng = np.random.default_rng(6)
    rot = geometry.so3_exp(_random_rotvecs(rng, 20))
    noisy = rot + 1e-3 * rng.standard_normal(rot.shape)
    out = geometry.orthonormalize(noisy)
    assert np.allclose(out @ np.swapaxes(out, 1, 2), np.eye(3), atol=EXACT)
    assert np.allclose(np.linalg.det(out), 1.0, atol=EXACT)
    assert np.abs(out - rot).max() < 5e-3
    # Already a rotation: unchanged. A reflection comes back proper.
    assert np.allclose(geometry.orthonormalize(rot), rot, atol=EXACT)
    assert np.linalg.det(geometry.orthonormalize(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_rotation_error_is_the_angle_of_the_relative_rotation():
    # Paper eq. 4-2: |log(C^T C_hat)|, the same for a left or a right perturbation.
    rng = np.random.default_rng(7)
    rot = geometry.so3_exp(_random_rotvecs(rng, 30))
    delta = _random_rotvecs(rng, 30, max_angle=np.pi - 1e-3)
    ang = np.linalg.norm(delta, axis=1)
    assert np.allclose(geometry.rotation_error(rot, geometry.so3_exp(delta) @ rot), ang,
                       atol=1e-10)
    assert np.allclose(geometry.rotation_error(rot, rot @ geometry.so3_exp(delta)), ang,
                       atol=1e-10)


def test_kabsch_recovers_an_exact_rigid_transform():
    rng = np.random.default_rng(8)
    body = rng.standard_normal((5, 3))
    rot = geometry.so3_exp(np.array([0.4, -2.0, 1.1]))
    t = np.array([3.0, -1.0, 2.0])
    host = t + body @ rot.T
    t_hat, rot_hat = geometry.kabsch(body, host)
    assert np.allclose(rot_hat, rot, atol=1e-10)
    assert np.allclose(t_hat, t, atol=1e-10)


def test_kabsch_with_three_coplanar_points_returns_the_proper_rotation():
    # Three points are always coplanar: a reflection fits them as well, the det fix must pick
    # the proper rotation.
    rng = np.random.default_rng(9)
    body = geometry.regular_triangle(1.0)
    for phi in _random_rotvecs(rng, 20):
        rot = geometry.so3_exp(phi)
        host = np.array([1.0, 2.0, 3.0]) + body @ rot.T
        t_hat, rot_hat = geometry.kabsch(body, host)
        assert np.linalg.det(rot_hat) == pytest.approx(1.0)
        assert np.allclose(rot_hat, rot, atol=1e-10)


def test_kabsch_is_vectorised_and_weighted_least_squares_optimal():
    rng = np.random.default_rng(10)
    k = 6
    body = rng.standard_normal((k, 7, 3))
    rot = geometry.so3_exp(_random_rotvecs(rng, k))
    t = rng.standard_normal((k, 3))
    host = t[:, None] + np.einsum('kab,kmb->kma', rot, body) + 0.05 * rng.standard_normal(
        (k, 7, 3))
    w = rng.uniform(0.2, 2.0, (k, 7))
    t_hat, rot_hat = geometry.kabsch(body, host, w)
    assert t_hat.shape == (k, 3) and rot_hat.shape == (k, 3, 3)

    def cost(tt, cc, i):
        return np.sum(w[i] * np.sum((tt + body[i] @ cc.T - host[i]) ** 2, axis=1))

    # Optimality: no small rigid perturbation lowers the weighted cost.
    for i in range(k):
        best = cost(t_hat[i], rot_hat[i], i)
        for _ in range(20):
            dt = 1e-3 * rng.standard_normal(3)
            dr = geometry.so3_exp(1e-3 * rng.standard_normal(3))
            assert cost(t_hat[i] + dt, dr @ rot_hat[i], i) >= best


def test_regular_triangle_edges_circumradius_and_altitudes():
    edge = 2.5
    tri = geometry.regular_triangle(edge, center=(1.0, -2.0, 0.5))
    assert np.allclose(tri[:, 2], 0.5)
    for a, b in combinations(range(3), 2):
        assert np.linalg.norm(tri[a] - tri[b]) == pytest.approx(edge, abs=EXACT)
    centre = tri.mean(axis=0)
    assert np.allclose(centre, [1.0, -2.0, 0.5], atol=EXACT)
    assert np.allclose(np.linalg.norm(tri - centre, axis=1), geometry.triangle_circumradius(edge))
    assert geometry.triangle_circumradius(edge) == pytest.approx(edge / np.sqrt(3.0))
    assert np.allclose(geometry.triangle_altitudes(tri), edge * np.sqrt(3.0) / 2.0, atol=EXACT)


def test_regular_tetrahedron_edges_circumradius_and_altitudes():
    edge = 2.5
    tet = geometry.regular_tetrahedron(edge)
    # Base on the deck (z = 0) centred on the xy origin, apex above it.
    assert np.allclose(tet[:3, 2], 0.0) and tet[3, 2] > 0.0
    assert np.allclose(tet[:, :2].mean(axis=0), 0.0, atol=EXACT)
    for a, b in combinations(range(4), 2):
        assert np.linalg.norm(tet[a] - tet[b]) == pytest.approx(edge, abs=EXACT)
    centre = tet.mean(axis=0)
    assert np.allclose(np.linalg.norm(tet - centre, axis=1),
                       geometry.tetrahedron_circumradius(edge), atol=EXACT)
    assert geometry.tetrahedron_circumradius(edge) == pytest.approx(edge * np.sqrt(3.0 / 8.0))
    assert np.allclose(geometry.tetrahedron_altitudes(tet), edge * np.sqrt(2.0 / 3.0),
                       atol=EXACT)
    assert tet[3, 2] == pytest.approx(edge * np.sqrt(2.0 / 3.0))


@pytest.mark.parametrize('edge', [0.0, -1.0, np.nan, np.inf])
def test_regular_simplices_reject_a_non_positive_edge(edge):
    with pytest.raises(ValueError, match='^edge:'):
        geometry.regular_triangle(edge)
    with pytest.raises(ValueError, match='^edge:'):
        geometry.regular_tetrahedron(edge)


def _circumradius(points):
    # Centre c solves 2 (p_i - p_0) . c = |p_i|^2 - |p_0|^2 inside the simplex's affine hull.
    p0, rest = points[0], points[1:]
    a = 2.0 * (rest - p0)
    b = np.sum(rest ** 2, axis=1) - p0 @ p0
    c = np.linalg.lstsq(a, b, rcond=None)[0]
    if len(points) == 3:     # project onto the triangle's plane (lstsq gives the min-norm c)
        n = np.cross(points[1] - p0, points[2] - p0)
        n /= np.linalg.norm(n)
        c = c - ((c - p0) @ n) * n
    return np.linalg.norm(points - c, axis=1).mean()


def test_appendix_altitude_inequalities_hold_with_equality_for_regular_simplices():
    # Paper appendix: sum h_i^2 <= 64/9 R^2 (tetrahedron), <= 27/4 R^2 (triangle), equality
    # iff regular; 1e-9 relative covers rounding.
    rng = np.random.default_rng(11)
    tet = geometry.regular_tetrahedron(1.7)
    tri = geometry.regular_triangle(1.7)
    assert np.sum(geometry.tetrahedron_altitudes(tet) ** 2) == pytest.approx(
        64.0 / 9.0 * geometry.tetrahedron_circumradius(1.7) ** 2, rel=1e-9)
    assert np.sum(geometry.triangle_altitudes(tri) ** 2) == pytest.approx(
        27.0 / 4.0 * geometry.triangle_circumradius(1.7) ** 2, rel=1e-9)
    for _ in range(50):
        p = rng.standard_normal((4, 3))
        assert np.sum(geometry.tetrahedron_altitudes(p) ** 2) <= (
            64.0 / 9.0 * _circumradius(p) ** 2 * (1 + 1e-9))
        q = rng.standard_normal((3, 3))
        assert np.sum(geometry.triangle_altitudes(q) ** 2) <= (
            27.0 / 4.0 * _circumradius(q) ** 2 * (1 + 1e-9))


def test_shortest_altitude_is_the_best_subset_and_never_drops_when_adding_points():
    tet = geometry.regular_tetrahedron(2.0)
    assert geometry.shortest_altitude(tet) == pytest.approx(2.0 * np.sqrt(2.0 / 3.0))
    assert geometry.shortest_altitude(tet[:3]) == pytest.approx(np.sqrt(3.0))   # k = 3 default
    flat_extra = np.vstack([tet, [[0.1, 0.1, 0.0]]])      # a fifth anchor on the base plane
    assert geometry.shortest_altitude(flat_extra) == pytest.approx(
        geometry.shortest_altitude(tet))
    assert geometry.shortest_altitude_of_order(tet[:3], 4) == 0.0


def test_planar_and_linear_thickness_measure_flatness():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.002]])
    thick, normal, _ = geometry.planar_thickness(pts)
    # The best-fit plane tilts to halve the 2 mm offset of the fourth point.
    assert thick == pytest.approx(0.001, rel=1e-6)
    assert abs(normal[2]) == pytest.approx(1.0, abs=1e-5)
    line = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2.0]])
    assert geometry.linear_thickness(line) < 1e-12
    assert geometry.linear_thickness(pts) > 0.4


def test_quaternions_match_the_axis_angle_closed_form_with_their_signs():
    # q = (n sin(a/2), cos(a/2)) for angle a about unit axis n; for a in (pi, 2 pi) w < 0, so
    # the w >= 0 convention returns -q. Compared signed (not under abs), against rotations
    # built by Rodrigues' formula in the test (no scipy): a conjugate (inverse) quaternion or
    # a missing sign flip fails. 1e-12: rounding of O(1) quantities.
    rng = np.random.default_rng(13)
    axes = rng.standard_normal((40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(1e-3, np.pi - 1e-3, 20),
                             rng.uniform(np.pi + 1e-3, 2 * np.pi - 1e-3, 20)])
    for n, a in zip(axes, angles):
        rot = rodrigues(a * n)
        want = np.append(n * np.sin(a / 2), np.cos(a / 2))
        want = want if want[3] >= 0.0 else -want
        assert np.allclose(geometry.rotation_to_quaternion(rot), want, atol=EXACT)
        assert np.allclose(geometry.quaternion_to_rotation(want), rot, atol=EXACT)
        assert np.allclose(geometry.so3_exp(a * n), rot, atol=EXACT)
        # The log returns the equivalent vector of angle <= pi: a n, or (2 pi - a)(-n).
        back = a * n if a <= np.pi else (a - 2 * np.pi) * n
        assert np.allclose(geometry.so3_log(rot), back, atol=1e-10)


def test_compiled_so3_maps_follow_scipy():
    """The compiled exp/log take scipy's quaternion route: the same numbers to rounding."""
    rng = np.random.default_rng(21)
    phi = rng.normal(size=(2000, 3)) * rng.choice([1e-9, 1e-4, 0.1, 1.0, 3.0], (2000, 1))
    phi[:10] = 0.0
    # Angles right at pi, where the log's axis sign is decided.
    axis = rng.normal(size=(10, 3))
    phi[10:20] = np.pi * axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    rot = Rotation.from_rotvec(phi).as_matrix()
    assert np.abs(geometry.so3_exp(phi) - rot).max() <= 1e-15 * 8
    ours, ref = geometry.so3_log(rot), Rotation.from_matrix(rot).as_rotvec()
    # Away from pi the vectors agree; at pi, phi and -phi are the same rotation.
    ok = np.minimum(np.abs(ours - ref).max(-1), np.abs(ours + ref).max(-1))
    assert ok.max() <= 1e-12
    assert geometry.so3_log(rot[:5].reshape(5, 1, 3, 3)).shape == (5, 1, 3)


def test_kabsch_rotation_is_the_svd_solution_on_noisy_planar_sets():
    # The compiled form (Horn's quaternion) against the textbook SVD with the det fix, on the
    # case the solver meets: noisy per-tag points fitted to a flat tag triangle. Both return
    # the unique maximiser of tr(R^T cov); they differ by rounding amplified by 1/(eigengap),
    # which stays below 1e-8 on these sets (measured max 4e-10 over 20,000).
    rng = np.random.default_rng(11)
    k = 2000
    body = np.zeros((k, 3, 3))
    body[:, :, :2] = rng.standard_normal((k, 3, 2))
    rot = geometry.so3_exp(_random_rotvecs(rng, k))
    host = np.einsum('kab,kmb->kma', rot, body) + rng.standard_normal((k, 1, 3)) + \
        0.3 * rng.standard_normal((k, 3, 3))
    cb, ch = body.mean(1), host.mean(1)
    cov = np.einsum('kia,kib->kab', host - ch[:, None], body - cb[:, None]) / 3.0
    u, _, vt = np.linalg.svd(cov)
    d = np.ones((k, 3))
    d[:, 2] = np.sign(np.linalg.det(u @ vt))
    want = (u * d[:, None, :]) @ vt
    _, got = geometry.kabsch(body, host)
    assert np.abs(got - want).max() < 1e-8
    assert np.abs(np.linalg.det(got) - 1.0).max() < 1e-12
