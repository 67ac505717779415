"""Per-particle Hessians ∂²ψ/∂F² of the isotropic elastic energies, optionally projected to PSD.

For Newton on the incremental potential (implicit integration). Entry point:
``ElasticModel.energy_hessian``; the kernel here is ``energy_hessian_batch``.

Method (Teran, Sifakis, Irving & Fedkiw 2005; Smith, de Goes & Kim 2019). With the
rotation-signed SVD ``F = U Σ Vᵀ`` (``pnetsim.constitutive.svd``) and ``ψ(F) = ψ̂(σ)``, the
Hessian in the rotated basis ``δF̃ = Uᵀ δF V`` is block diagonal:

- a d×d block ``A = ∂²ψ̂/∂σᵢ∂σⱼ`` acting on ``diag δF̃``;
- for each pair i < j a 2×2 block on ``(δF̃ᵢⱼ, δF̃ⱼᵢ)`` with eigenvectors ``(1, ±1)/√2`` and
  eigenvalues ``λₛ = (ψ̂ᵢ − ψ̂ⱼ)/(σᵢ − σⱼ)`` (symmetric mode) and
  ``λₐ = (ψ̂ᵢ + ψ̂ⱼ)/(σᵢ + σⱼ)`` (antisymmetric mode), ``ψ̂ᵢ = ∂ψ̂/∂σᵢ``.

So ``H = M K Mᵀ`` with ``M = U ⊗ V`` orthogonal (``M[(r,s),(a,b)] = U[r,a] V[s,b]``, F flattened
row-major, index ``a*d + b``) and K that block-diagonal matrix. Projection to the nearest PSD
matrix (Frobenius) is exact and cheap: clamp the eigenvalues of A (2×2 closed form; 3×3 cyclic
Jacobi, skipped when Sylvester's criterion says A is already positive definite) and ``λₛ, λₐ`` at
zero, then rotate back. It equals the eigen-projection of the full d²×d² Hessian.

The ratios are evaluated without dividing differences, so σᵢ = σⱼ and σᵢ + σⱼ ≈ 0 need no
limit branches:

- Neo-Hookean and Neo-Hookean-Borden have ``ψ̂ᵢ = a σᵢ − c/σᵢ`` with a, c symmetric in σ, hence
  ``λₛ = a + c/(σᵢσⱼ)`` and ``λₐ = a − c/(σᵢσⱼ)`` exactly (``σᵢσⱼ ≥ J/σₖ > 0`` while
  ``J > J_MIN``).
- StVK-Hencky, ``τᵢ = 2μ lᵢ + λ Σ l``, ``lᵢ = log |σᵢ|``: ψ̂ is even in each σᵢ, so the
  ratios are computed for ``s = |σ|`` (sᵢ ≥ sⱼ) and a pair of opposite signs swaps them:
  ``λₛ⁺ = (2μ(φ(x) − lⱼ) − λ Σ l)/(sᵢsⱼ)`` with ``x = (sᵢ − sⱼ)/sⱼ``,
  ``φ(x) = log1p(x)/x = sⱼ (lᵢ − lⱼ)/(sᵢ − sⱼ)`` (φ(0) = 1), and
  ``λₐ⁺ = (τᵢ/sᵢ + τⱼ/sⱼ)/(sᵢ + sⱼ)``. So an inverted particle with σᵢ + σⱼ = 0 (equal |σ|)
  is as regular as an uninverted one with equal σ.

Clamp regions: the Hessian is that of the *clamped* energy ``energy_density``:

- Neo-Hookean, ``det F ≤ J_MIN`` (``log J_c`` constant): ``ψ = ½μ F:F + const``, so H = μ I.
- Neo-Hookean-Borden, ``det F ≤ J_MIN``: ``ψ = ½μ J_MIN^{-2/d} F:F + const``, H = μ J_MIN^{-2/d} I.
- StVK-Hencky, ``|σᵢ| ≤ SIGMA_MIN``: ψ̂ does not depend on that σᵢ, so ``ψ̂ᵢ = 0`` and
  row/column i of A vanish; a pair with one clamped member has ``λ = ψ̂ᵢ/(sᵢ ∓ sⱼ)``, exact
  where ``sᵢ − sⱼ > SIGMA_MIN`` and with that floor on the denominator otherwise (there the
  clamped energy has a kink and an unbounded Hessian: the floor keeps it finite,
  ~|ψ̂ᵢ|/SIGMA_MIN); both clamped: 0.

Note (numba cache): ``cache=True`` keys each kernel on this file only; after editing
``svd.py`` delete ``pnetsim/constitutive/__pycache__/*.nb[ic]``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pnetsim.constitutive.svd import svd2, svd3_row

#: Model codes of ``energy_hessian_batch`` (keyed by ``ElasticModel.elasticity``).
HENCKY, NEO_HOOKEAN, NEO_HOOKEAN_BORDEN = 0, 1, 2
MODEL_CODES = {
    "stvk_hencky": HENCKY,
    "neo_hookean": NEO_HOOKEAN,
    "neo_hookean_borden": NEO_HOOKEAN_BORDEN,
}
#: Sweep cap of the 3×3 symmetric Jacobi eigen-solve (quadratic convergence: 3–5 typical).
_JACOBI_SWEEPS = 12


# --------------------------------------------------------------------------- principal blocks


@njit(cache=True, inline="always")
def _hencky_axis(sig, i, d, smin):
    """(|σᵢ|, log max(|σᵢ|, smin), 1/|σᵢ| or 0 when clamped, sgn σᵢ); axis 2 of 2D is inert."""
    if i >= d:
        return 1.0, 0.0, 0.0, 1.0
    si = abs(sig[i])
    if si > smin:
        return si, math.log(si), 1.0 / si, math.copysign(1.0, sig[i])
    return si, math.log(smin), 0.0, math.copysign(1.0, sig[i])


@njit(cache=True, inline="always")
def _hencky_principal(sig, d, mu, lam, smin, A, ls, la):
    """A ← ∂²ψ̂/∂σ², (ls, la) ← pair eigenvalues: StVK-Hencky, ``lᵢ = log max(|σᵢ|, smin)``.

    ψ̂ is even in each σᵢ, so everything is computed from ``s = |σ|`` and then signed:
    ``Aᵢⱼ`` gets ``sgn σᵢ sgn σⱼ`` and a pair with opposite signs swaps (λₛ, λₐ).
    """
    s0, l0, i0, g0 = _hencky_axis(sig, 0, d, smin)
    s1, l1, i1, g1 = _hencky_axis(sig, 1, d, smin)
    s2, l2, i2, g2 = _hencky_axis(sig, 2, d, smin)
    ltr = lam * (l0 + l1 + l2)
    ss = (s0, s1, s2)
    logs = (l0, l1, l2)
    invs = (i0, i1, i2)
    sgns = (g0, g1, g2)
    # ψ̂ᵢ for s = |σ| (0 when clamped).
    grads = ((2.0 * mu * l0 + ltr) * i0, (2.0 * mu * l1 + ltr) * i1, (2.0 * mu * l2 + ltr) * i2)
    for i in range(d):
        ii = invs[i]
        for j in range(i, d):
            v = lam * ii * invs[j]
            if i == j:
                v += (2.0 * mu * ii - grads[i]) * ii
            else:
                v *= sgns[i] * sgns[j]
            A[i, j] = v
            A[j, i] = v
    k = 0
    for i in range(d):
        for j in range(i + 1, d):
            si, sj, li, lj, gi, gj = ss[i], ss[j], logs[i], logs[j], grads[i], grads[j]
            ii, ij = invs[i], invs[j]
            if si < sj:  # keep si ≥ sj (|σ| need not be sorted)
                si, sj, li, lj, gi, gj, ii, ij = sj, si, lj, li, gj, gi, ij, ii
            if ij > 0.0:  # both active (si ≥ sj > smin)
                x = (si - sj) * ij
                phi = math.log1p(x) / x if x != 0.0 else 1.0
                lsym = (2.0 * mu * (phi - lj) - ltr) * (ii * ij)
                lanti = (gi + gj) / (si + sj)
            elif ii > 0.0:
                lsym = gi / max(si - sj, smin)
                lanti = gi / (si + sj)
            else:
                lsym = 0.0
                lanti = 0.0
            if sgns[i] != sgns[j]:
                lsym, lanti = lanti, lsym
            ls[k] = lsym
            la[k] = lanti
            k += 1


@njit(cache=True, inline="always")
def _neo_hookean_principal(sig, d, mu, lam, jmin, borden, A, ls, la):
    """A, (ls, la) of Neo-Hookean (``borden`` False) or Neo-Hookean-Borden (True)."""
    J = sig[0] * sig[1]
    S = sig[0] * sig[0] + sig[1] * sig[1]
    if d == 3:
        J *= sig[2]
        S += sig[2] * sig[2]
    if J <= jmin:
        # log J_c is constant: ψ = ½ a F:F + const, H = a I.
        a = mu * jmin ** (-2.0 / d) if borden else mu
        for i in range(d):
            for j in range(d):
                A[i, j] = a if i == j else 0.0
        for k in range(d * (d - 1) // 2):
            ls[k] = a
            la[k] = a
        return
    i0, i1 = 1.0 / sig[0], 1.0 / sig[1]
    i2 = 1.0 / sig[2] if d == 3 else 0.0
    inv = (i0, i1, i2)
    if borden:
        kappa = 2.0 / 3.0 * mu + lam
        mg = mu * J ** (-2.0 / d)
        a = mg
        c = mg * S / d - 0.5 * kappa * (J * J - 1.0)
        cross = 2.0 * mg * S / (d * d) + kappa * J * J
        w = 2.0 * mg / d
        for i in range(d):
            for j in range(i, d):
                v = (cross - w * (sig[i] * sig[i] + sig[j] * sig[j])) * (inv[i] * inv[j])
                if i == j:
                    v += mg + c * (inv[i] * inv[i])
                A[i, j] = v
                A[j, i] = v
    else:
        a = mu
        c = mu - lam * math.log(J)
        for i in range(d):
            for j in range(i, d):
                v = lam * (inv[i] * inv[j])
                if i == j:
                    v += mu + c * (inv[i] * inv[i])
                A[i, j] = v
                A[j, i] = v
    k = 0
    for i in range(d):
        for j in range(i + 1, d):
            r = c * (inv[i] * inv[j])
            ls[k] = a + r
            la[k] = a - r
            k += 1


@njit(cache=True, inline="always")
def _radial_return_principal(sig, d, mu, lam, smin, radius, k, secant, A, ls, la):
    """A, (ls, la) of von Mises's condensed energy W on StVK-Hencky (``VonMises``).

    With ``e = dev l``, ``s = ‖e‖``: elastic (Hencky) while ``s ≤ radius``; beyond it the
    return scales the deviatoric stress to ``2μ g(s) e/s``, ``g = radius + k (s − radius)``.
    That stress is Hencky's with ``μ' = μβ``, ``λ' = λ + 2μ(1 − β)/d`` (β = g/s), so the pair
    eigenvalues (first derivatives only) are Hencky's with (μ', λ'); the log-space tangent
    adds ``2μ(k − β) e eᵀ/s²`` to theirs, i.e. ``Aᵢⱼ += 2μ(k − β) eᵢeⱼ/(s² sᵢsⱼ)`` signed.
    ``secant`` leaves that term out: Hencky's Hessian with (μ', λ'), the secant modulus 2μβ
    in every deviatoric direction, radial too (``radial.py``, "Secant tangent").
    """
    _, l0, i0, g0 = _hencky_axis(sig, 0, d, smin)
    _, l1, i1, g1 = _hencky_axis(sig, 1, d, smin)
    _, l2, i2, g2 = _hencky_axis(sig, 2, d, smin)  # inert in 2D: l2 = 0, i2 = 0
    m = (l0 + l1 + l2) / d
    e = (l0 - m, l1 - m, l2 - m if d == 3 else 0.0)
    s = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if s <= radius:
        _hencky_principal(sig, d, mu, lam, smin, A, ls, la)
        return
    beta = (radius + k * (s - radius)) / s
    _hencky_principal(sig, d, mu * beta, lam + 2.0 * mu * (1.0 - beta) / d, smin, A, ls, la)
    if secant:
        return
    w = 2.0 * mu * (k - beta) / (s * s)
    # fᵢ = eᵢ ∂lᵢ/∂σᵢ = eᵢ sgn σᵢ / |σᵢ| (0 on a clamped axis, where lᵢ is constant).
    f = (e[0] * g0 * i0, e[1] * g1 * i1, e[2] * g2 * i2)
    for i in range(d):
        for j in range(d):
            A[i, j] += w * f[i] * f[j]


# --------------------------------------------------------------------------- PSD projection


@njit(cache=True, inline="always")
def _project2(a, b, c):
    """The nearest PSD matrix to the symmetric 2×2 [[a, b], [b, c]] (closed form): (a, b, c)."""
    if a >= 0.0 and c >= 0.0 and a * c - b * b >= 0.0:
        return a, b, c
    m = 0.5 * (a + c)
    r = math.hypot(0.5 * (a - c), b)
    e1 = m + r
    if e1 <= 0.0:
        return 0.0, 0.0, 0.0
    e2 = m - r
    if e2 >= 0.0:  # already PSD (the minor test above lost to round-off)
        return a, b, c
    # e1 × projector onto its eigenvector: e1 (A − e2 I)/(e1 − e2).
    f = e1 / (2.0 * r)
    return f * (a - e2), f * b, f * (c - e2)


@njit(cache=True, inline="always")
def _project3(A, W):
    """A ← nearest PSD of the symmetric 3×3 A: Sylvester shortcut, else cyclic Jacobi."""
    a00, a01, a02 = A[0, 0], A[0, 1], A[0, 2]
    a11, a12, a22 = A[1, 1], A[1, 2], A[2, 2]
    m2 = a00 * a11 - a01 * a01
    if a00 > 0.0 and m2 > 0.0:
        det = a22 * m2 - a11 * a02 * a02 - a00 * a12 * a12 + 2.0 * a01 * a02 * a12
        if det > 0.0:
            return
    for i in range(3):
        for j in range(3):
            W[i, j] = 1.0 if i == j else 0.0
    nrm = 0.0
    for i in range(3):
        for j in range(3):
            nrm += A[i, j] * A[i, j]
    tol = 1e-32 * nrm
    for _ in range(_JACOBI_SWEEPS):
        off = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
        if off <= tol:
            break
        for p, q, r in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
            apq = A[p, q]
            if apq == 0.0:
                continue
            app, aqq = A[p, p], A[q, q]
            a = aqq - app
            g = 2.0 * apq
            t = math.copysign(1.0, a) * g / (abs(a) + math.sqrt(a * a + g * g))
            c = 1.0 / math.sqrt(1.0 + t * t)
            s = t * c
            arp, arq = A[r, p], A[r, q]
            A[p, p] = app - t * apq
            A[q, q] = aqq + t * apq
            A[p, q] = A[q, p] = 0.0
            A[r, p] = A[p, r] = c * arp - s * arq
            A[r, q] = A[q, r] = s * arp + c * arq
            for k in range(3):
                wp, wq = W[k, p], W[k, q]
                W[k, p] = c * wp - s * wq
                W[k, q] = s * wp + c * wq
    e0, e1, e2 = max(A[0, 0], 0.0), max(A[1, 1], 0.0), max(A[2, 2], 0.0)
    for i in range(3):
        for j in range(i, 3):
            v = W[i, 0] * W[j, 0] * e0 + W[i, 1] * W[j, 1] * e1 + W[i, 2] * W[j, 2] * e2
            A[i, j] = v
            A[j, i] = v


# --------------------------------------------------------------------------- assembly


@njit(cache=True, inline="always")
def _assemble(U, V, A, ls, la, d, M, T, out, q):
    """out[q] ← M K Mᵀ, M = U ⊗ V, K = blockdiag(A on diag δF̃, pair blocks)."""
    dd = d * d
    for r in range(d):
        for s in range(d):
            for a in range(d):
                for b in range(d):
                    M[r * d + s, a * d + b] = U[r, a] * V[s, b]
    # T = M K, column by column.
    for b in range(d):
        cb = b * d + b
        for p in range(dd):
            v = 0.0
            for a in range(d):
                v += M[p, a * d + a] * A[a, b]
            T[p, cb] = v
    k = 0
    for i in range(d):
        for j in range(i + 1, d):
            al = 0.5 * (ls[k] + la[k])
            be = 0.5 * (ls[k] - la[k])
            cij, cji = i * d + j, j * d + i
            for p in range(dd):
                mij, mji = M[p, cij], M[p, cji]
                T[p, cij] = al * mij + be * mji
                T[p, cji] = be * mij + al * mji
            k += 1
    # Upper triangle of T Mᵀ, mirrored: exactly symmetric.
    for p in range(dd):
        for r in range(p, dd):
            v = 0.0
            for c in range(dd):
                v += T[p, c] * M[r, c]
            out[q, p, r] = v
            out[q, r, p] = v


@njit(cache=True, inline="always")
def _finish_2d(r, A, ls, la, project, out, q):
    """out[q] ← M K Mᵀ in 2D, in scalars: K's modes are the diagonal ones D_a = vec(u_a v_aᵀ)
    (weights A, projected to PSD if ``project``) and the pair's s, a = vec(u₀v₁ᵀ ± u₁v₀ᵀ)
    (weights λₛ/2, λₐ/2, clamped at 0), so H = Σ_ab A_ab D_a D_bᵀ + ½λₛ s sᵀ + ½λₐ a aᵀ.
    ``r`` is ``svd2``'s tuple (U row-major, σ, V row-major)."""
    u00, u01, u10, u11, v00, v01, v10, v11 = r[0], r[1], r[2], r[3], r[6], r[7], r[8], r[9]
    a00, a01, a11, hs, ha = A[0, 0], A[0, 1], A[1, 1], 0.5 * ls[0], 0.5 * la[0]
    if project:
        a00, a01, a11 = _project2(a00, a01, a11)
        hs, ha = max(hs, 0.0), max(ha, 0.0)
    d0 = (u00 * v00, u00 * v10, u10 * v00, u10 * v10)
    d1 = (u01 * v01, u01 * v11, u11 * v01, u11 * v11)
    m01 = (u00 * v01, u00 * v11, u10 * v01, u10 * v11)
    m10 = (u01 * v00, u01 * v10, u11 * v00, u11 * v10)
    for p in range(4):
        e0 = a00 * d0[p] + a01 * d1[p]
        e1 = a01 * d0[p] + a11 * d1[p]
        sp, ap = hs * (m01[p] + m10[p]), ha * (m01[p] - m10[p])
        for c in range(p, 4):
            v = e0 * d0[c] + e1 * d1[c] + sp * (m01[c] + m10[c]) + ap * (m01[c] - m10[c])
            out[q, p, c] = v
            out[q, c, p] = v


@njit(cache=True, inline="always")
def _svd_2d(F, q, sig):
    """``svd2`` of F[q]; σ also into ``sig`` (the principal functions read it)."""
    r = svd2(F[q, 0, 0], F[q, 0, 1], F[q, 1, 0], F[q, 1, 1])
    sig[0], sig[1] = r[4], r[5]
    return r


@njit(cache=True, inline="always")
def _load_svd3(F, q, U, V, sig):
    """U, σ, V ← the rotation-signed SVD of the 3×3 F[q]."""
    r3 = svd3_row(F, q)
    for i in range(3):
        for j in range(3):
            U[i, j] = r3[3 * i + j]
            V[i, j] = r3[12 + 3 * i + j]
        sig[i] = r3[9 + i]


@njit(cache=True, inline="always")
def _finish_3d(project, U, V, A, W, ls, la, M, T, out, q):
    """Clamp A's and the pair eigenvalues at 0 (``project``), then out[q] ← M K Mᵀ (3D)."""
    if project:
        _project3(A, W)
        for k in range(3):
            ls[k] = max(ls[k], 0.0)
            la[k] = max(la[k], 0.0)
    _assemble(U, V, A, ls, la, 3, M, T, out, q)


@njit(cache=True)
def _hencky_batch(F, out, mu, lam, smin, project):
    U, V, A, W, sig, ls, la, M, T = _scratch()
    if F.shape[1] == 2:  # a literal d per loop, so the small loops unroll
        for q in range(F.shape[0]):
            r = _svd_2d(F, q, sig)
            _hencky_principal(sig, 2, mu, lam, smin, A, ls, la)
            _finish_2d(r, A, ls, la, project, out, q)
    else:
        for q in range(F.shape[0]):
            _load_svd3(F, q, U, V, sig)
            _hencky_principal(sig, 3, mu, lam, smin, A, ls, la)
            _finish_3d(project, U, V, A, W, ls, la, M, T, out, q)


@njit(cache=True)
def _neo_hookean_batch(F, out, mu, lam, jmin, borden, project):
    U, V, A, W, sig, ls, la, M, T = _scratch()
    if F.shape[1] == 2:
        for q in range(F.shape[0]):
            r = _svd_2d(F, q, sig)
            _neo_hookean_principal(sig, 2, mu, lam, jmin, borden, A, ls, la)
            _finish_2d(r, A, ls, la, project, out, q)
    else:
        for q in range(F.shape[0]):
            _load_svd3(F, q, U, V, sig)
            _neo_hookean_principal(sig, 3, mu, lam, jmin, borden, A, ls, la)
            _finish_3d(project, U, V, A, W, ls, la, M, T, out, q)


@njit(cache=True)
def _scratch():
    """Per-call work arrays of the batch kernels: U, V, A, W (3×3), σ, λₛ, λₐ (3), M, T (9×9)."""
    return (
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.zeros(3),
        np.empty(3),
        np.empty(3),
        np.empty((9, 9)),
        np.empty((9, 9)),
    )


def energy_hessian_batch(F, out, code, mu, lam, smin, jmin, project) -> None:
    """out[q] ← ∂²ψ/∂F² (``(N, d², d²)``) of model ``code`` at F[q], PSD-projected if ``project``.

    ``smin``/``jmin`` are elasticity.SIGMA_MIN/J_MIN. One compiled kernel per model family (a
    kernel that branched on ``code`` per particle ran at half the speed); scratch is allocated
    once per call, not per particle.
    """
    if code == HENCKY:
        _hencky_batch(F, out, mu, lam, smin, project)
    else:
        _neo_hookean_batch(F, out, mu, lam, jmin, code == NEO_HOOKEAN_BORDEN, project)


@njit(cache=True)
def radial_return_hessian_batch(F, radius, k, out, mu, lam, smin, project, secant):
    """out[q] ← ∂²W/∂F² of von Mises's condensed energy (``_radial_return_principal``) with
    yield radius ``radius[q]`` (log strain) and hardening ratio ``k``, or its secant form
    (``secant``), PSD-projected if ``project``. Scratch is allocated once per call."""
    U, V, A, W, sig, ls, la, M, T = _scratch()
    if F.shape[1] == 2:
        for q in range(F.shape[0]):
            r = _svd_2d(F, q, sig)
            _radial_return_principal(sig, 2, mu, lam, smin, radius[q], k, secant, A, ls, la)
            _finish_2d(r, A, ls, la, project, out, q)
    else:
        for q in range(F.shape[0]):
            _load_svd3(F, q, U, V, sig)
            _radial_return_principal(sig, 3, mu, lam, smin, radius[q], k, secant, A, ls, la)
            _finish_3d(project, U, V, A, W, ls, la, M, T, out, q)
