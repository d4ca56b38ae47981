"""Tolerances for comparing two fp32 code paths, derived from the arithmetic rather than from one machine.

Two code paths that compute the same function in fp32 (batched vs per-env, a prefix vs the full sequence,
gathered vs one process) differ only in the order of their sums: GEMM blocking, SIMD width (AVX2 vs AVX512 vs
none), oneDNN/MKL/OpenBLAS kernels and thread counts all reorder them. A sum of n products rounded in any order
is within gamma_n = n*u (u = 2^-24, fp32's unit roundoff) of the exact one, relative to the sum of the terms'
magnitudes (Higham, Accuracy and Stability of Numerical Algorithms, 3.1). To first order each of a network's
`depth` sequential reductions adds such an error, so two orderings differ by at most about 2 * depth * n * u of
the values' scale. That worst case is far above what happens (errors are random-walk, ~sqrt(n) u), which is the
headroom: a real bug (a wrong mask, a dropped frame, a stale cache) moves scores by O(scale), five or more
orders of magnitude above the bound.
"""

from __future__ import annotations

import numpy as np

FP32_UNIT_ROUNDOFF = 2.0**-24


def fp32_atol(scale: float, *, terms: int, depth: int) -> float:
    """Largest difference two fp32 summation orders can make: 2 paths x depth reductions x gamma_terms."""
    return 2.0 * depth * terms * FP32_UNIT_ROUNDOFF * float(scale)


def assert_fp32_close(got, want, *, terms: int, depth: int, scale: float | None = None) -> None:
    """`got` and `want` agree to `fp32_atol` of their scale (the largest magnitude of `want` unless given).

    The tolerance is absolute at the values' scale, not per element: an element that happens to sit near 0 is
    computed with the same absolute error as its neighbours, so a per-element relative tolerance is meaningless
    for it (that is what made rtol=1e-5 fail on another CPU)."""
    got = np.asarray(got, dtype=np.float64)
    want = np.asarray(want, dtype=np.float64)
    scale = float(np.abs(want).max()) if scale is None else scale
    atol = fp32_atol(max(scale, 1e-30), terms=terms, depth=depth)
    np.testing.assert_allclose(got, want, rtol=0, atol=atol,
                               err_msg=f"fp32 bound: 2 x depth {depth} x {terms} terms x u x scale {scale:.3g}")


def critic_reductions(critic) -> dict[str, int]:
    """(terms, depth) of a critic's longest fp32 reduction chain, from its config: six sequential reductions per
    transformer layer (q/k/v, scores, attention x V, out-projection, fc1, fc2) in the frame encoder and the
    temporal transformer, plus projection, final norm and head; the longest sum is the widest MLP input."""
    cfg = critic.config
    vision = cfg.vision_config or {}
    width = int(vision.get("hidden_size", cfg.embed_dim))
    terms = max(4 * cfg.embed_dim, int(vision.get("intermediate_size", 4 * width)), width, cfg.max_frames)
    depth = 6 * (int(vision.get("num_hidden_layers", 4)) + cfg.temporal_layers) + 3
    return {"terms": terms, "depth": depth}


def temporal_reductions(critic) -> dict[str, int]:
    """(terms, depth) of the temporal transformer and head alone (scores from given frame features)."""
    cfg = critic.config
    return {"terms": max(4 * cfg.embed_dim, cfg.max_frames), "depth": 6 * cfg.temporal_layers + 3}
