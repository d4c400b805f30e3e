import numpy as np
import pytest

from fdir.simulator import frames


def random_quats(n, seed=0):
    q = np.random.default_rng(seed).standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_attitude_matrix_is_a_rotation():
    for q in random_quats(20):
        a = frames.quat_to_dcm(q)
        assert np.allclose(a @ a.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(a) == pytest.approx(1.0, abs=1e-14)


def test_passive_rotation_about_z():
    angle = np.deg2rad(30.0)
    q = np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])
    # rotating the frame by +30 deg about z turns the x axis's components by -30 deg
    assert np.allclose(frames.quat_to_dcm(q) @ [1.0, 0.0, 0.0],
                       [np.cos(angle), -np.sin(angle), 0.0], atol=1e-15)


def test_hamilton_product_composes_attitude_matrices():
    for p, q in zip(random_quats(10, 1), random_quats(10, 2)):
        lhs = frames.quat_to_dcm(frames.quat_mul(p, q))
        assert np.allclose(lhs, frames.quat_to_dcm(q) @ frames.quat_to_dcm(p), atol=1e-14)


def test_dcm_to_quat_round_trip():
    for q in random_quats(50, 3):
        back = frames.dcm_to_quat(frames.quat_to_dcm(q))
        assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12


def test_rotate_jacobian_matches_finite_differences():
    v = np.array([0.3, -0.5, 0.8])
    for q in random_quats(5, 4):
        jac = frames.rotate_jacobian(q, v)
        for j in range(4):
            dq = np.zeros(4)
            dq[j] = 1e-6
            # A(q) v is a polynomial in q, defined off the unit sphere too
            numeric = (frames.quat_to_dcm(q + dq) @ v - frames.quat_to_dcm(q - dq) @ v) / 2e-6
            assert np.allclose(jac[:, j], numeric, atol=1e-8)


def test_kinematics_matrix_identity():
    w = np.array([0.01, -0.02, 0.03])
    for q in random_quats(5, 5):
        assert np.allclose(frames.omega_matrix(w) @ q, frames.xi_matrix(q) @ w, atol=1e-16)


def test_orbit_frame_axes():
    r = np.array([[7.0e6, 0.0, 0.0]])
    v = np.array([[0.0, 7.5e3, 0.0]])
    a = frames.eci_to_orbit_dcm(r, v)[0]
    assert np.allclose(a @ r[0] / 7.0e6, [0.0, 0.0, -1.0])  # z to nadir
    assert np.allclose(a @ [0.0, 0.0, 1.0], [0.0, -1.0, 0.0])  # y against the orbit normal
    assert np.allclose(a @ v[0] / 7.5e3, [1.0, 0.0, 0.0])  # x along track (circular)
