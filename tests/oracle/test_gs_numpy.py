"""Self-checks of :mod:`tests.oracle.gs_numpy` (3DGS colour): constants, orthonormality on an
exact quadrature, signs against the CUDA formulas, gsplat's degree-4 recurrence, PLY layout."""

import math

import numpy as np
import pytest

from . import gs_numpy as g
from . import sh_numpy as o

RNG = np.random.default_rng(7)
DIRS = RNG.normal(size=(64, 3)) * RNG.uniform(0.2, 30.0, size=(64, 1))  # non-unit on purpose
P = math.pi


def _sphere_rule(n_theta, n_phi):
    """Gauss-Legendre in cos(theta) x uniform phi: exact for SH products of total degree
    < min(2 n_theta, n_phi)."""
    t, w = np.polynomial.legendre.leggauss(n_theta)
    phi = 2 * P * (np.arange(n_phi) + 0.5) / n_phi
    s = np.sqrt(1 - t * t)
    d = np.stack([np.outer(s, np.cos(phi)), np.outer(s, np.sin(phi)),
                  np.outer(t, np.ones(n_phi))], axis=-1).reshape(-1, 3)
    return d, np.repeat(w * 2 * P / n_phi, n_phi)


@pytest.mark.parametrize("value, exact", [
    (g.SH_C0, 0.5 / math.sqrt(P)), (g.SH_C1, math.sqrt(3 / (4 * P))),
    (g.SH_C2[0], 0.5 * math.sqrt(15 / P)), (g.SH_C2[1], -0.5 * math.sqrt(15 / P)),
    (g.SH_C2[2], 0.25 * math.sqrt(5 / P)), (g.SH_C2[3], -0.5 * math.sqrt(15 / P)),
    (g.SH_C2[4], 0.25 * math.sqrt(15 / P)),
    (g.SH_C3[0], -0.25 * math.sqrt(35 / (2 * P))), (g.SH_C3[1], 0.5 * math.sqrt(105 / P)),
    (g.SH_C3[2], -0.25 * math.sqrt(21 / (2 * P))), (g.SH_C3[3], 0.25 * math.sqrt(7 / P)),
    (g.SH_C3[4], -0.25 * math.sqrt(21 / (2 * P))), (g.SH_C3[5], 0.25 * math.sqrt(105 / P)),
    (g.SH_C3[6], -0.25 * math.sqrt(35 / (2 * P))),
    (g.SH_C4[0], 0.75 * math.sqrt(35 / P)), (g.SH_C4[1], -0.75 * math.sqrt(35 / (2 * P))),
    (g.SH_C4[2], 0.75 * math.sqrt(5 / P)), (g.SH_C4[3], -0.75 * math.sqrt(5 / (2 * P))),
    (g.SH_C4[4], 3 / 16 / math.sqrt(P)), (g.SH_C4[5], -0.75 * math.sqrt(5 / (2 * P))),
    (g.SH_C4[6], 0.375 * math.sqrt(5 / P)), (g.SH_C4[7], -0.75 * math.sqrt(35 / (2 * P))),
    (g.SH_C4[8], 3 / 16 * math.sqrt(35 / P)),
])
def test_constants_match_closed_forms(value, exact):
    """The printed literals are the textbook normalisations to the last digit or two."""
    assert isinstance(value, np.float64)
    assert value == pytest.approx(exact, rel=1e-15, abs=0)


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_basis_is_orthonormal_on_exact_quadrature(degree):
    """int B_i B_j dw = delta_ij (a sign flip per column leaves the Gram matrix unchanged),
    so the constants are those of the real orthonormal SH."""
    d, w = _sphere_rule(6, 12)  # exact to total degree 11 >= 2 * 4
    B = g.gs_basis(d, degree)
    assert B.shape == (len(d), (degree + 1) ** 2)
    gram = B.T @ (w[:, None] * B)
    np.testing.assert_allclose(gram, np.eye(B.shape[1]), rtol=0, atol=1e-10)


def test_basis_is_condon_shortley_real_sh():
    """Every (l, m) column equals (-1)^m times the no-phase real SH of docs/conventions.md,
    evaluated by a different algorithm (spherical angles + normalised Legendre recurrence in
    sh_numpy)."""
    np.testing.assert_allclose(g.gs_basis(DIRS, 4), o.cs_sign(4) * o.real_sh(DIRS, 4),
                               rtol=0, atol=1e-14)


@pytest.mark.parametrize("k, axis, sign", [(1, 1, -1), (2, 2, +1), (3, 0, -1)])
def test_band1_signs_as_in_compute_color_from_sh(k, axis, sign):
    """forward.cu: result = SH_C0 sh[0] - SH_C1 y sh[1] + SH_C1 z sh[2] - SH_C1 x sh[3] + 0.5."""
    sh = np.zeros((len(DIRS), 4, 3))
    sh[:, k, :] = [1.0, 2.0, -3.0]
    unit = DIRS / np.linalg.norm(DIRS, axis=1, keepdims=True)
    expect = sign * g.SH_C1 * unit[:, axis:axis + 1] * np.array([1.0, 2.0, -3.0]) + 0.5
    np.testing.assert_allclose(g.gs_color(sh, DIRS, 1), expect, rtol=0, atol=1e-15)


def test_degree0_is_dc_plus_half_and_ignores_direction():
    sh = RNG.normal(size=(5, 1, 3))
    dirs = np.zeros((5, 3))  # allowed at degree 0: the direction is never used
    np.testing.assert_allclose(g.gs_color(sh, dirs, 0), g.SH_C0 * sh[:, 0] + 0.5, atol=1e-16)


def _gsplat_sloan_degree4(d):
    """gsplat sh_coeffs_to_color_fast, band 4, with its own literals (Sloan, JCGT 2013)."""
    x, y, z = (d / np.linalg.norm(d, axis=1, keepdims=True)).T
    z2 = z * z
    fC1, fS1 = x * x - y * y, 2 * x * y
    fC2, fS2 = x * fC1 - y * fS1, x * fS1 + y * fC1
    fC3, fS3 = x * fC2 - y * fS2, x * fS2 + y * fC2
    p6 = 0.9461746957575601 * z2 - 0.3153915652525201
    p12 = z * (1.865881662950577 * z2 - 1.119528997770346)
    t0 = z * (-4.683325804901025 * z2 + 2.007139630671868)
    t1 = 3.31161143515146 * z2 - 0.47308734787878
    t2 = -1.770130769779931 * z
    a = 0.6258357354491763
    return np.stack([a * fS3, t2 * fS2, t1 * fS1, t0 * y,
                     1.984313483298443 * z * p12 - 1.006230589874905 * p6,
                     t0 * x, t1 * fC1, t2 * fC2, a * fC3], axis=1)


def test_degree4_equals_gsplat_recurrence():
    np.testing.assert_allclose(g.gs_basis(DIRS, 4)[:, 16:], _gsplat_sloan_degree4(DIRS),
                               rtol=0, atol=1e-13)


def test_color_is_invariant_to_direction_length():
    sh = RNG.normal(size=(len(DIRS), 25, 3))
    ref = g.gs_color(sh, DIRS, 4)
    for s in (1e-6, 0.37, 8.0, 1e6):
        np.testing.assert_allclose(g.gs_color(sh, s * DIRS, 4), ref, rtol=0, atol=1e-13)


def test_channels_are_independent_rgb_last():
    """sh[n, k] is one RGB vec3: changing the G coefficients changes only the G colour."""
    sh = RNG.normal(size=(len(DIRS), 16, 3))
    sh2 = sh.copy()
    sh2[:, :, 1] += RNG.normal(size=(len(DIRS), 16))
    a, b = g.gs_color(sh, DIRS, 3), g.gs_color(sh2, DIRS, 3)
    np.testing.assert_array_equal(a[:, [0, 2]], b[:, [0, 2]])
    assert np.all(a[:, 1] != b[:, 1])


def test_clamp_is_max_zero_after_the_half_offset():
    sh = RNG.normal(size=(len(DIRS), 16, 3))
    raw, clamped = g.gs_color(sh, DIRS, 3), g.gs_color(sh, DIRS, 3, clamp=True)
    assert (raw < 0).any() and (raw > 0).any()
    np.testing.assert_array_equal(clamped, np.maximum(raw, 0.0))


def test_lower_degree_uses_leading_coefficients():
    """As in the CUDA code (stride max_coeffs), degree d reads only sh[:, :(d+1)^2]."""
    sh = RNG.normal(size=(len(DIRS), 16, 3))
    np.testing.assert_allclose(g.gs_color(sh, DIRS, 1), g.gs_color(sh[:, :4], DIRS, 1),
                               rtol=0, atol=0)
    expect = (g.gs_basis(DIRS, 2) * sh[:, :9, 0]).sum(axis=1) + 0.5
    np.testing.assert_allclose(g.gs_color(sh, DIRS, 2)[:, 0], expect, rtol=0, atol=1e-14)


def test_ply_to_sh_layout_degree3():
    """f_rest is channel-major: 15 coefficients of R, then of G, then of B."""
    N, K = 2, 16
    f_dc = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    f_rest = 100.0 * np.arange(1, N + 1)[:, None] + np.arange(3 * (K - 1))[None, :]
    sh = g.ply_to_sh(f_dc, f_rest, 3)
    assert sh.shape == (N, K, 3)
    np.testing.assert_array_equal(sh[:, 0, :], f_dc)
    for j, (k, c) in {0: (1, 0), 14: (15, 0), 15: (1, 1), 16: (2, 1), 30: (1, 2),
                      44: (15, 2)}.items():
        np.testing.assert_array_equal(sh[:, k, c], f_rest[:, j])
    # every f_rest value lands exactly once
    np.testing.assert_array_equal(np.sort(sh[:, 1:, :].reshape(N, -1), axis=1), f_rest)


@pytest.mark.parametrize("degree", [0, 1, 2, 4])
def test_ply_to_sh_layout_other_degrees(degree):
    K = (degree + 1) ** 2
    f_rest = np.arange(3 * (K - 1), dtype=float)[None, :]
    sh = g.ply_to_sh(np.zeros((1, 3)), f_rest, degree)
    for c in range(3):
        for k in range(1, K):
            assert sh[0, k, c] == c * (K - 1) + k - 1


@pytest.mark.parametrize("call, err", [
    (lambda: g.gs_basis(DIRS, 5), ValueError),
    (lambda: g.gs_basis(DIRS, -1), ValueError),
    (lambda: g.gs_basis(DIRS, 2.0), TypeError),
    (lambda: g.gs_basis(DIRS, True), TypeError),
    (lambda: g.gs_basis(DIRS[:, :2], 1), ValueError),
    (lambda: g.gs_basis(DIRS[0], 1), ValueError),
    (lambda: g.gs_basis(np.zeros((1, 3)), 1), ValueError),
    (lambda: g.gs_basis(np.array([[np.nan, 0, 1]]), 1), ValueError),
    (lambda: g.gs_color(np.zeros((64, 3, 3)), DIRS, 1), ValueError),
    (lambda: g.gs_color(np.zeros((64, 4)), DIRS, 1), ValueError),
    (lambda: g.gs_color(np.zeros((63, 4, 3)), DIRS, 1), ValueError),
    (lambda: g.ply_to_sh(np.zeros((2, 3)), np.zeros((2, 44)), 3), ValueError),
    (lambda: g.ply_to_sh(np.zeros((2, 4)), np.zeros((2, 45)), 3), ValueError),
])
def test_bad_input_raises(call, err):
    with pytest.raises(err):
        call()
