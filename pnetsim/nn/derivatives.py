"""Closed-form ∂NN/∂F and ∂²NN/∂F² of a PlasticityNet (``pnetsim.nn.network``): one batched
pass each, no autograd graph.

For the MLP ``y(x)`` (linear layers ``z_l = W_l a_{l−1} + b_l``, ``a_l = σ(z_l)``, output
``w·a_L``) the input gradient is ``δ_0`` of the backward recursion ``δ_L = w``,
``δ_{l−1} = W_lᵀ (δ_l ⊙ σ'(z_l))``, and the input Hessian is
``Σ_l J_lᵀ diag(δ_l ⊙ σ''(z_l)) J_l`` with ``J_l = ∂z_l/∂x`` (propagated forward): linear
layers add no curvature. The features are ``A = (U₀ᵀ F V₀) Σ₀⁻¹ − I`` over the box (linear in
F) and, in 3D, the quadratic and cubic sign invariants of A, whose Jacobian and second
derivatives are written out below; through the frame, ∂NN/∂F = e U₀ (∂y/∂A ⊘ Σ₀) V₀ᵀ with e the
energy scale (the box cancels). ``EnergyModel`` uses these when the file is a PlasticityNet and
the tests check them against autograd; they are faster (docs/models.md, "Cost").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np
import torch

from pnetsim.nn.network import feature_count

#: Flat indices (3a + b) of A's entries used by the 3D features (network.PlasticityNet.features).
_DIAG = (0, 4, 8)
_PA = (1, 5, 2)  # A01, A12, A02
_PB = (3, 7, 6)  # A10, A21, A20


#: Where softplus's slope is taken at most: below it σ(z) = e^z underflows (to 0 at −745,
#: whose log would make z − log σ(z) infinite); softplus(−700) = 1e-304, so nothing is lost.
SOFTPLUS_FLOOR = -700.0


def _act1(name: str, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """σ(z), σ'(z). Softplus from its slope s = sigmoid(z) as z − log s (absolute error
    ε(|z| + 1), 2e-13 at most above the floor): a sigmoid and a log pass instead of
    ``torch.nn.functional.softplus`` (exp and log1p, slower) beside the sigmoid
    (``bench/network_gradient.py`` times both). torch's softplus returns z above z = 20, up
    to 2e-9 from softplus, whose slope the sigmoid is: here E and ∂E agree there too."""
    if name == "softplus":
        z = z.clamp(min=SOFTPLUS_FLOOR)
        s = torch.sigmoid(z)
        return z.sub_(torch.log(s)), s
    if name == "tanh":
        t = torch.tanh(z)
        return t, 1.0 - t * t
    if name == "silu":
        s = torch.sigmoid(z)
        return z * s, s + z * s * (1.0 - s)
    raise ValueError(f"unknown activation {name!r}")


def _act(name: str, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """σ(z), σ'(z), σ''(z)."""
    a, s1 = _act1(name, z)
    if name == "softplus":  # σ' is the logistic s, σ'' = s (1 − s)
        return a, s1, s1 * (1.0 - s1)
    if name == "tanh":  # σ'' = −2 σ σ'
        return a, s1, -2.0 * a * s1
    s = torch.sigmoid(z)  # silu
    return a, s1, s * (1.0 - s) * (2.0 + z * (1.0 - 2.0 * s))


def chunk_rows(linears: list[tuple[torch.Tensor, torch.Tensor]]) -> int:
    """Rows per MLP pass of a large batch: 2¹⁵ over the widest layer, within [1024, 2048], so
    that a layer's temporaries (rows × width doubles, about ten per pass) stay in one core's L2
    cache. Eager torch writes every op's result to memory; past a few thousand rows one pass
    costs more per row (``bench/network_gradient.py`` prints one pass against chunks)."""
    width = max(W.shape[0] for W, _ in linears)
    return min(2048, max(1024, 32768 // width))


def _in_chunks(pass_, linears, activation, x, rows):
    """``pass_(linears, activation, x)``, over row chunks of ``rows`` (None: ``chunk_rows``)
    where the batch has more than four chunks' rows, else (and for ``rows = 0``) in one pass:
    a chunk's pass costs some 15 op dispatches, which smaller batches do not win back. The
    outputs (each (n, …)) are written into whole ones; row-wise, so the values are the same."""
    n = x.shape[0]
    rows = chunk_rows(linears) if rows is None else rows
    if rows <= 0 or n <= 4 * rows:
        return pass_(linears, activation, x)
    first = pass_(linears, activation, x[:rows])
    outs = tuple(torch.empty((n, *t.shape[1:]), dtype=t.dtype) for t in first)
    for o, t in zip(outs, first, strict=True):
        o[:rows] = t
    for s in range(rows, n, rows):
        for o, t in zip(outs, pass_(linears, activation, x[s : s + rows]), strict=True):
            o[s : s + rows] = t
    return outs


def mlp_input_gradient(
    linears: list[tuple[torch.Tensor, torch.Tensor]],
    activation: str,
    x: torch.Tensor,
    rows: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(y (n,), ∂y/∂x (n, k)) of y = MLP(x) with hidden ``linears[:-1]``, in chunks of
    ``rows`` (``_in_chunks``)."""
    return _in_chunks(_mlp_input_gradient, linears, activation, x, rows)


def _mlp_input_gradient(linears, activation, x):
    a = x
    slopes = []
    for W, b in linears[:-1]:
        a, s1 = _act1(activation, torch.addmm(b, a, W.T))
        slopes.append((W, s1))
    w, b = linears[-1]
    y = torch.addmm(b, a, w.T).squeeze(-1)
    delta = w[0].expand(x.shape[0], -1)
    for W, s1 in reversed(slopes):
        delta = (delta * s1) @ W
    return y, delta


def mlp_input_hessian(
    linears: list[tuple[torch.Tensor, torch.Tensor]],
    activation: str,
    x: torch.Tensor,
    rows: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(∂y/∂x (n, k), ∂²y/∂x² (n, k, k)) of y = MLP(x) with hidden ``linears[:-1]``, in chunks
    of ``rows`` (``_in_chunks``)."""
    return _in_chunks(_mlp_input_hessian, linears, activation, x, rows)


def _mlp_input_hessian(linears, activation, x):
    n, k = x.shape
    a = x
    J = None
    saved = []
    for W, b in linears[:-1]:
        z = a @ W.T + b
        # ∂z/∂x: the first layer's is W for every particle (kept unbatched)
        Jz = W if J is None else torch.matmul(W, J)
        a, s1, s2 = _act(activation, z)
        saved.append((W, Jz, s1, s2))
        J = s1[:, :, None] * (Jz if Jz.dim() == 3 else Jz[None])
    delta = linears[-1][0][0].expand(n, -1)
    H = torch.zeros(n, k, k, dtype=x.dtype)
    for W, Jz, s1, s2 in reversed(saved):
        w = delta * s2
        if Jz.dim() == 2:  # Σ_h w_h W_h ⊗ W_h: one matrix product
            H = H + (w @ (Jz[:, :, None] * Jz[:, None, :]).reshape(Jz.shape[0], k * k)).reshape(
                n, k, k
            )
        else:
            H = H + torch.bmm((Jz * w[:, :, None]).transpose(1, 2), Jz)
        delta = (delta * s1) @ W
    return delta, H


def _tables() -> dict[str, torch.Tensor]:
    """Index tables of the 3D features' first and second derivatives in vec(A) (3a + b).

    Jacobian entries: constants (diag), ``coef · a[src]`` (quadratic features) and
    ``a[s1] · a[s2]`` (triples); second derivatives: constants (quadratic) and ``a[src]``
    (triples), each as (feature, flat position) lists.
    """
    jc, jl, jp, sc, sl = [], [], [], [], []
    for k, i in enumerate(_DIAG):
        jc.append((k * 9 + i, 1.0))
    for p in range(3):
        ia, ib = _PA[p], _PB[p]
        jl += [((3 + p) * 9 + ia, 2.0, ia), ((6 + p) * 9 + ib, 2.0, ib)]
        jl += [((9 + p) * 9 + ia, 1.0, ib), ((9 + p) * 9 + ib, 1.0, ia)]
        sc += [(3 + p, ia * 9 + ia, 2.0), (6 + p, ib * 9 + ib, 2.0)]
        sc += [(9 + p, ia * 9 + ib, 1.0), (9 + p, ib * 9 + ia, 1.0)]
    for t in range(8):
        idx = [(_PA if (t >> (2 - p)) & 1 == 0 else _PB)[p] for p in range(3)]
        k = 12 + t
        for p, q, r in ((0, 1, 2), (1, 0, 2), (2, 0, 1)):
            jp.append((k * 9 + idx[p], idx[q], idx[r]))
        for p, q, r in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
            sl += [(k, idx[p] * 9 + idx[q], idx[r]), (k, idx[q] * 9 + idx[p], idx[r])]

    def col(rows, j, dtype=torch.long):
        return torch.tensor([r[j] for r in rows], dtype=dtype)

    return {
        "jc_pos": col(jc, 0),
        "jc_val": col(jc, 1, torch.float64),
        "jl_pos": col(jl, 0),
        "jl_coef": col(jl, 1, torch.float64),
        "jl_src": col(jl, 2),
        "jp_pos": col(jp, 0),
        "jp_s1": col(jp, 1),
        "jp_s2": col(jp, 2),
        "sc_feat": col(sc, 0),
        "sc_pos": col(sc, 1),
        "sc_val": col(sc, 2, torch.float64),
        "sl_feat": col(sl, 0),
        "sl_pos": col(sl, 1),
        "sl_src": col(sl, 2),
    }


_T = _tables()


def _feature_jacobian(A: torch.Tensor) -> torch.Tensor:
    """3D: J_f (n, 20, 9) = ∂f/∂vec(A)."""
    n = A.shape[0]
    a = A.reshape(n, 9)
    t = _T
    J = torch.zeros(n, 180, dtype=A.dtype)
    J[:, t["jc_pos"]] = t["jc_val"]
    J.index_add_(1, t["jl_pos"], a[:, t["jl_src"]] * t["jl_coef"])
    J.index_add_(1, t["jp_pos"], a[:, t["jp_s1"]] * a[:, t["jp_s2"]])
    return J.reshape(n, 20, 9)


def _feature_derivatives(A: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """3D: J_f (n, 20, 9) = ∂f/∂vec(A) and Σ_k g_k ∂²f_k/∂vec(A)² (n, 9, 9)."""
    n = A.shape[0]
    a = A.reshape(n, 9)
    t = _T
    J = _feature_jacobian(A)
    S = torch.zeros(n, 81, dtype=A.dtype)
    S.index_add_(1, t["sc_pos"], g[:, t["sc_feat"]] * t["sc_val"])
    S.index_add_(1, t["sl_pos"], g[:, t["sl_feat"]] * a[:, t["sl_src"]])
    return J, S.reshape(n, 9, 9)


@dataclass(frozen=True)
class NetworkParts:
    """What the closed forms read from a PlasticityNet module, read once: attribute access on
    a TorchScript module costs microseconds, which a call on a few hundred particles feels.
    The weights are the module's own tensors (no copy); ``l_center`` … ``h_half`` are the
    scalings of ``PlasticityNet.features`` (log-stretches, hardening columns)."""

    linears: list[tuple[torch.Tensor, torch.Tensor]]
    activation: str
    box: float
    energy_scale: float
    features: Callable
    l_center: float
    l_half: float
    h_index: np.ndarray
    h_center: np.ndarray
    h_half: np.ndarray


def network_parts(module) -> NetworkParts:
    """The ``NetworkParts`` of a PlasticityNet ``module`` (TorchScript or eager)."""
    layers = [c for _, c in module.mlp.named_children()]
    return NetworkParts(
        linears=[(m.weight.detach(), m.bias.detach()) for m in layers if hasattr(m, "weight")],
        activation=_activation_name(layers),
        box=float(module.box),
        energy_scale=float(module.energy_scale),
        features=module.features,
        l_center=float(module.l_center),
        l_half=float(module.l_half),
        h_index=module.h_index.numpy().astype(np.int64),
        h_center=module.h_center.numpy().astype(np.float64),
        h_half=module.h_half.numpy().astype(np.float64),
    )


@nb.njit(cache=True, inline="always")
def _scaled_inputs(q, col, l0, l_center, l_half, h, h_index, h_center, h_half, x):
    """x[q, col:] ← (l₀ − l_c)/l_h, then the hardening columns (h − h_c)/h_h: the inputs after
    the stretch features."""
    d = l0.shape[1]
    for a in range(d):
        x[q, col + a] = (l0[q, a] - l_center) / l_half
    for k in range(h_index.shape[0]):
        x[q, col + d + k] = (h[q, h_index[k]] - h_center[k]) / h_half[k]


@nb.njit(cache=True, inline="always")
def _stretch_of(F, U0, l0, V0, inv_box, q, d, A):
    """A[q] ← ((U₀ᵀ F V₀) Σ₀⁻¹ − I) / box (``d`` literal, so the small loops unroll)."""
    for b in range(d):
        inv_s = inv_box / np.exp(l0[q, b])
        for a in range(d):
            acc = 0.0
            for i in range(d):
                fv = 0.0
                for k in range(d):
                    fv += F[q, i, k] * V0[q, k, b]
                acc += U0[q, i, a] * fv
            A[q, a, b] = acc * inv_s - (inv_box if a == b else 0.0)


@nb.njit(cache=True)
def _relative_stretches(F, U0, l0, V0, inv_box, A):
    """A[q] ← ((U₀ᵀ F V₀) Σ₀⁻¹ − I) / box for every particle, 2D or 3D: the stretch features'
    argument, shared by the features and, in 3D, their chain rule."""
    if F.shape[1] == 2:
        for q in range(F.shape[0]):
            _stretch_of(F, U0, l0, V0, inv_box, q, 2, A)
    else:
        for q in range(F.shape[0]):
            _stretch_of(F, U0, l0, V0, inv_box, q, 3, A)


@nb.njit(cache=True, inline="always")
def _piola(G, U0, l0, V0, scale, q, d, P):
    """P[q] ← e U₀ (G ⊘ Σ₀) V₀ᵀ, G = ∂y/∂A (column b of G over σ₀_b; the box cancels;
    ``d`` literal)."""
    for b in range(d):
        s = np.exp(l0[q, b])
        for a in range(d):
            G[a, b] /= s
    for i in range(d):
        for j in range(d):
            acc = 0.0
            for a in range(d):
                row = 0.0
                for b in range(d):
                    row += G[a, b] * V0[q, j, b]
                acc += U0[q, i, a] * row
            P[q, i, j] = scale * acc


@nb.njit(cache=True)
def _features_2d(A, l0, l_center, l_half, h, h_index, h_center, h_half, x):
    """2D ``PlasticityNet.features`` into x (n, 6 + k): A row-major, then (l₀ − l_c)/l_h and
    the scaled hardening columns (one pass, no batched 2×2 products: torch's cost 0.1 µs per
    particle and op)."""
    for q in range(A.shape[0]):
        for a in range(2):
            for b in range(2):
                x[q, 2 * a + b] = A[q, a, b]
        _scaled_inputs(q, 4, l0, l_center, l_half, h, h_index, h_center, h_half, x)


@nb.njit(cache=True)
def _features_3d(A, l0, l_center, l_half, h, h_index, h_center, h_half, x):
    """3D ``PlasticityNet.features`` into x (n, 23 + k): A's diagonal, the quadratic sign
    invariants pa², pb², pa·pb and the 8 triples of pa = (A01, A12, A02), pb = (A10, A21, A20),
    then (l₀ − l_c)/l_h and the scaled hardening columns."""
    pa, pb = np.empty(3), np.empty(3)
    for q in range(A.shape[0]):
        for i in range(3):
            x[q, i] = A[q, i, i]
        pa[0], pa[1], pa[2] = A[q, 0, 1], A[q, 1, 2], A[q, 0, 2]
        pb[0], pb[1], pb[2] = A[q, 1, 0], A[q, 2, 1], A[q, 2, 0]
        for i in range(3):
            x[q, 3 + i] = pa[i] * pa[i]
            x[q, 6 + i] = pb[i] * pb[i]
            x[q, 9 + i] = pa[i] * pb[i]
        for t in range(8):  # bit 2 − i of t picks pb over pa for factor i
            x0 = pb[0] if (t >> 2) & 1 else pa[0]
            x1 = pb[1] if (t >> 1) & 1 else pa[1]
            x2 = pb[2] if t & 1 else pa[2]
            x[q, 12 + t] = x0 * x1 * x2
        _scaled_inputs(q, 20, l0, l_center, l_half, h, h_index, h_center, h_half, x)


@nb.njit(cache=True)
def _stress_3d(A, U0, l0, V0, gx, scale, P):
    """P = e U₀ (∂y/∂A ⊘ Σ₀) V₀ᵀ, ∂y/∂A through the features' Jacobian at A (the chain rule
    of ``_features_3d``, written out)."""
    G = np.empty((3, 3))
    pa, pb, da, db = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    ia, ja = (0, 1, 0), (1, 2, 2)  # pa_i = A[ia_i, ja_i], pb_i = A[ja_i, ia_i]
    for q in range(A.shape[0]):
        for i in range(3):
            pa[i], pb[i] = A[q, ia[i], ja[i]], A[q, ja[i], ia[i]]
            da[i] = 2.0 * pa[i] * gx[q, 3 + i] + pb[i] * gx[q, 9 + i]
            db[i] = 2.0 * pb[i] * gx[q, 6 + i] + pa[i] * gx[q, 9 + i]
        for t in range(8):
            s0, s1, s2 = (t >> 2) & 1, (t >> 1) & 1, t & 1
            x0 = pb[0] if s0 else pa[0]
            x1 = pb[1] if s1 else pa[1]
            x2 = pb[2] if s2 else pa[2]
            g = gx[q, 12 + t]
            if s0:
                db[0] += g * x1 * x2
            else:
                da[0] += g * x1 * x2
            if s1:
                db[1] += g * x0 * x2
            else:
                da[1] += g * x0 * x2
            if s2:
                db[2] += g * x0 * x1
            else:
                da[2] += g * x0 * x1
        for i in range(3):
            G[i, i] = gx[q, i]
            G[ia[i], ja[i]], G[ja[i], ia[i]] = da[i], db[i]
        _piola(G, U0, l0, V0, scale, q, 3, P)


@nb.njit(cache=True)
def _stress_2d(gx, U0, l0, V0, scale, P):
    """P = e U₀ (∂y/∂A ⊘ Σ₀) V₀ᵀ from the MLP's input gradient gx (its first 4 columns: the
    2D features are A itself)."""
    G = np.empty((2, 2))
    for q in range(gx.shape[0]):
        G[0, 0], G[0, 1], G[1, 0], G[1, 1] = gx[q, 0], gx[q, 1], gx[q, 2], gx[q, 3]
        _piola(G, U0, l0, V0, scale, q, 2, P)


def _relative_stretch(F: torch.Tensor, frame: tuple, box: float) -> torch.Tensor:
    """A = ((U₀ᵀ F V₀) Σ₀⁻¹ − I) / box."""
    U0, l0, V0 = frame
    eye = torch.eye(F.shape[-1], dtype=F.dtype)
    return (U0.transpose(-1, -2) @ F @ V0 / torch.exp(l0)[:, None, :] - eye) / box


def plasticitynet_gradient(
    net: NetworkParts, F: torch.Tensor, frame: tuple, h: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(NN (n,), ∂NN/∂F (n, d, d)) of a PlasticityNet (its ``network_parts``) at F."""
    n, d = F.shape[0], F.shape[-1]
    box, scale = net.box, net.energy_scale
    U, L, V = (np.ascontiguousarray(t.numpy()) for t in frame)
    Fa, ha = np.ascontiguousarray(F.numpy()), np.ascontiguousarray(h.numpy())
    A, x = np.empty((n, d, d)), np.empty((n, feature_count(d) + d + net.h_index.shape[0]))
    _relative_stretches(Fa, U, L, V, 1.0 / box, A)
    features = _features_2d if d == 2 else _features_3d
    features(A, L, net.l_center, net.l_half, ha, net.h_index, net.h_center, net.h_half, x)
    with torch.no_grad():
        y, gx = mlp_input_gradient(net.linears, net.activation, torch.from_numpy(x))
    gx, P = np.ascontiguousarray(gx.numpy()), np.empty((n, d, d))
    if d == 2:
        _stress_2d(gx, U, L, V, scale, P)
    else:
        _stress_3d(A, U, L, V, gx, scale, P)
    return scale * box * y, torch.from_numpy(P)


def plasticitynet_hessian(
    net: NetworkParts, F: torch.Tensor, frame: tuple, h: torch.Tensor
) -> torch.Tensor:
    """∂²NN/∂F² (n, d², d²) of a PlasticityNet (its ``network_parts``) at F."""
    U0, l0, V0 = frame
    n, d = F.shape[0], F.shape[-1]
    box = net.box
    with torch.no_grad():
        x = net.features(F, U0, l0, V0, h)
        gx, Hx = mlp_input_hessian(net.linears, net.activation, x)
        # T = ∂vec(A)/∂vec(F): A_ab = (U0ᵀ F V0)_ab / (S_b box) − δ_ab/box
        S = torch.exp(l0)
        Vs = V0 / (S * box)[:, None, :]  # column b of V0 over S_b box
        T = U0.transpose(1, 2)[:, :, None, :, None] * Vs.transpose(1, 2)[:, None, :, None, :]
        T = T.reshape(n, d * d, d * d)
        if d == 2:
            HA = Hx[:, :4, :4]
        else:
            Jf, S2 = _feature_derivatives(_relative_stretch(F, frame, box), gx[:, :20])
            HA = Jf.transpose(1, 2) @ Hx[:, :20, :20] @ Jf + S2
        H = T.transpose(1, 2) @ HA @ T
    return net.energy_scale * box * H


def _activation_name(layers) -> str:
    for m in layers:
        name = getattr(m, "original_name", type(m).__name__)
        low = name.lower()
        for act in ("softplus", "tanh", "silu"):
            if act in low:
                return act
    raise ValueError("no known activation in the module's MLP")


def is_plasticitynet(module) -> bool:
    return all(hasattr(module, a) for a in ("mlp", "features", "box", "energy_scale", "frame"))
