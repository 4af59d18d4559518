"""The HMPS energy of one particle, defined once (docs/formulation.md §2).

Every numba code that evaluates the energy or its stress calls these functions: the passes of
:mod:`hmps.kernels` (whose forces and Hessian products are the energy's derivatives written by
hand, checked against finite differences of it in ``tests/test_hmps_energy.py``) and the
removal energies of :mod:`hmps.removal`.

* the least-squares displacement gradient ``H_i = B_i A_i^{-1}`` (``F_i = I + H_i``, exact for
  affine motion) from the bond sums ``B_i = sum_j w_ij (u_j - u_i) (x) r0_ij`` and the inverse
  moment matrix (:func:`displacement_gradient`);
* St Venant-Kirchhoff *[paper]*: the Green strain ``E = (H + H^T + H^T H)/2``
  (:func:`green_strain`), ``W = mu E:E + lam/2 (tr E)^2`` (:func:`svk_energy`), its stress
  ``S = dW/dE = 2 mu E + lam tr(E) I`` (:func:`svk_stress`) and ``Pi = F S``
  (:func:`first_piola`);
* Kondo's oscillation suppression ``U_art,i = V_i c/2 sum_j w_ij |u_j - u_i - H_i r0_ij|^2``,
  ``c = d E_art / S``: a bond's residual of the fit (:func:`fit_residual`), its weighted square
  (:func:`art_bond`) and the particle's energy from their sum (:func:`art_energy`);
* the linearisations the tangent needs: ``dE`` (:func:`green_strain_rate`) and ``dPi``
  (:func:`first_piola_rate`); ``dH = H(v)`` and ``dS = S(dE)`` because both maps are linear.

Matrices are tuples in row-major order (``H``: 9 entries ``h00 h01 h02 h10 ... h22``), symmetric
ones 6 entries ``(xx, yy, zz, xy, xz, yz)``; tuples of scalars stay in registers where a small
array would be a heap allocation per particle.  The functions are ``inline="always"`` and carry
no fast-math flags of their own: numba inlines them into its IR, so each caller's flags apply
(the kernels' :data:`hmps.kernels.FASTMATH`, none in :mod:`hmps.removal`, whose differences of
two evaluations must cancel exactly).
"""

from __future__ import annotations

from numba import njit


@njit(inline="always")
def displacement_gradient(b, a):  # noqa: ANN001, ANN201
    """``H = B A^{-1}`` [-] from the bond sums ``B`` [m] and ``A^{-1}`` [1/m^2], 9-tuples each."""
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = b
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    return (
        b00 * a0 + b01 * a3 + b02 * a6,
        b00 * a1 + b01 * a4 + b02 * a7,
        b00 * a2 + b01 * a5 + b02 * a8,
        b10 * a0 + b11 * a3 + b12 * a6,
        b10 * a1 + b11 * a4 + b12 * a7,
        b10 * a2 + b11 * a5 + b12 * a8,
        b20 * a0 + b21 * a3 + b22 * a6,
        b20 * a1 + b21 * a4 + b22 * a7,
        b20 * a2 + b21 * a5 + b22 * a8,
    )


@njit(inline="always")
def green_strain(h):  # noqa: ANN001, ANN201
    """Green strain ``E = (H + H^T + H^T H)/2`` [-] of a 9-tuple ``H``, as a 6-tuple."""
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = h
    return (
        h00 + 0.5 * (h00 * h00 + h10 * h10 + h20 * h20),
        h11 + 0.5 * (h01 * h01 + h11 * h11 + h21 * h21),
        h22 + 0.5 * (h02 * h02 + h12 * h12 + h22 * h22),
        0.5 * (h01 + h10 + h00 * h01 + h10 * h11 + h20 * h21),
        0.5 * (h02 + h20 + h00 * h02 + h10 * h12 + h20 * h22),
        0.5 * (h12 + h21 + h01 * h02 + h11 * h12 + h21 * h22),
    )


@njit(inline="always")
def svk_energy(e, lam, mu):  # noqa: ANN001, ANN201
    """SVK energy density ``W = mu E:E + lam/2 (tr E)^2`` [J/m^3] of a strain 6-tuple.

    ``lam, mu``: Lamé constants [Pa].
    """
    e00, e11, e22, e01, e02, e12 = e
    tr = e00 + e11 + e22
    ee = e00 * e00 + e11 * e11 + e22 * e22 + 2.0 * (e01 * e01 + e02 * e02 + e12 * e12)  # E:E
    return mu * ee + 0.5 * lam * tr * tr


@njit(inline="always")
def svk_stress(e, lam, mu):  # noqa: ANN001, ANN201
    """Second Piola-Kirchhoff stress ``S = dW/dE = 2 mu E + lam tr(E) I`` [Pa], a 6-tuple.

    Linear in ``E``: the stress rate of a strain rate ``dE`` is ``svk_stress(dE)``.
    """
    e00, e11, e22, e01, e02, e12 = e
    tr = e00 + e11 + e22
    return (
        2.0 * mu * e00 + lam * tr,
        2.0 * mu * e11 + lam * tr,
        2.0 * mu * e22 + lam * tr,
        2.0 * mu * e01,
        2.0 * mu * e02,
        2.0 * mu * e12,
    )


@njit(inline="always")
def first_piola(h, s):  # noqa: ANN001, ANN201
    """First Piola-Kirchhoff stress ``Pi = F S = dW/dF`` [Pa], ``F = I + H``: a 9-tuple."""
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = h
    s00, s11, s22, s01, s02, s12 = s
    return (
        (1.0 + h00) * s00 + h01 * s01 + h02 * s02,
        (1.0 + h00) * s01 + h01 * s11 + h02 * s12,
        (1.0 + h00) * s02 + h01 * s12 + h02 * s22,
        h10 * s00 + (1.0 + h11) * s01 + h12 * s02,
        h10 * s01 + (1.0 + h11) * s11 + h12 * s12,
        h10 * s02 + (1.0 + h11) * s12 + h12 * s22,
        h20 * s00 + h21 * s01 + (1.0 + h22) * s02,
        h20 * s01 + h21 * s11 + (1.0 + h22) * s12,
        h20 * s02 + h21 * s12 + (1.0 + h22) * s22,
    )


@njit(inline="always")
def green_strain_rate(h, d):  # noqa: ANN001, ANN201
    """``dE = (dH + dH^T + dH^T H + H^T dH)/2``: :func:`green_strain` linearised at ``H``.

    ``d = dH`` (9-tuple); returns a 6-tuple.
    """
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = h
    d00, d01, d02, d10, d11, d12, d20, d21, d22 = d
    return (
        d00 + (h00 * d00 + h10 * d10 + h20 * d20),
        d11 + (h01 * d01 + h11 * d11 + h21 * d21),
        d22 + (h02 * d02 + h12 * d12 + h22 * d22),
        0.5 * (d01 + d10 + d00 * h01 + d10 * h11 + d20 * h21 + h00 * d01 + h10 * d11 + h20 * d21),
        0.5 * (d02 + d20 + d00 * h02 + d10 * h12 + d20 * h22 + h00 * d02 + h10 * d12 + h20 * d22),
        0.5 * (d12 + d21 + d01 * h02 + d11 * h12 + d21 * h22 + h01 * d02 + h11 * d12 + h21 * d22),
    )


@njit(inline="always")
def first_piola_rate(h, s, d, t):  # noqa: ANN001, ANN201
    """``dPi = dH S + F dS`` [Pa]: :func:`first_piola` linearised at ``(H, S)``.

    ``d = dH`` (9-tuple), ``t = dS`` (6-tuple); returns a 9-tuple.
    """
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = h
    s00, s11, s22, s01, s02, s12 = s
    d00, d01, d02, d10, d11, d12, d20, d21, d22 = d
    t00, t11, t22, t01, t02, t12 = t
    return (
        d00 * s00 + d01 * s01 + d02 * s02 + (1.0 + h00) * t00 + h01 * t01 + h02 * t02,
        d00 * s01 + d01 * s11 + d02 * s12 + (1.0 + h00) * t01 + h01 * t11 + h02 * t12,
        d00 * s02 + d01 * s12 + d02 * s22 + (1.0 + h00) * t02 + h01 * t12 + h02 * t22,
        d10 * s00 + d11 * s01 + d12 * s02 + h10 * t00 + (1.0 + h11) * t01 + h12 * t02,
        d10 * s01 + d11 * s11 + d12 * s12 + h10 * t01 + (1.0 + h11) * t11 + h12 * t12,
        d10 * s02 + d11 * s12 + d12 * s22 + h10 * t02 + (1.0 + h11) * t12 + h12 * t22,
        d20 * s00 + d21 * s01 + d22 * s02 + h20 * t00 + h21 * t01 + (1.0 + h22) * t02,
        d20 * s01 + d21 * s11 + d22 * s12 + h20 * t01 + h21 * t11 + (1.0 + h22) * t12,
        d20 * s02 + d21 * s12 + d22 * s22 + h20 * t02 + h21 * t12 + (1.0 + h22) * t22,
    )


@njit(inline="always")
def fit_residual(du0, du1, du2, h, x0, x1, x2):  # noqa: ANN001, ANN201
    """One bond's residual of the least-squares fit, ``u_j - u_i - H_i r0_ij`` [m] (3-tuple).

    ``du = u_j - u_i`` [m], ``x = r0_ij`` [m], ``h = H_i`` (9-tuple).
    """
    return (
        du0 - (h[0] * x0 + h[1] * x1 + h[2] * x2),
        du1 - (h[3] * x0 + h[4] * x1 + h[5] * x2),
        du2 - (h[6] * x0 + h[7] * x1 + h[8] * x2),
    )


@njit(inline="always")
def art_bond(w, q):  # noqa: ANN001, ANN201
    """A bond's term ``w |q|^2`` [m^2] of ``U_art``, for its weight ``w`` and fit residual ``q``."""
    return w * (q[0] * q[0] + q[1] * q[1] + q[2] * q[2])


@njit(inline="always")
def art_energy(c_art, vol, res):  # noqa: ANN001, ANN201
    """A particle's ``U_art = V c/2 sum_j w |q_j|^2`` [J] from ``res``, its :func:`art_bond` summed.

    ``c_art = d E_art / S`` [Pa/m^2], ``vol = V_i`` [m^3].
    """
    return 0.5 * c_art * vol * res
