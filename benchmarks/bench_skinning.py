"""Benchmark the skinning core: Eq. 3.2 layouts (fwd+bwd), exact LBS image rendering, and the fraction
of this machine's memory bandwidth the Eq. 3.2 renderer reaches.

    python benchmarks/bench_skinning.py [--repeats 10] [--sizes 64 128]

Batch B=8, n=4 targets, m=15 joints, RGBA. The bandwidth is measured in the same run by a large
tensor copy (bytes read + bytes written per second). The "fused bound" is the time a single pass
would need that reads the bind image and weights once and writes the n outputs once; the fraction
reported is bound / measured forward time of the default layout. Ends with one JSON line.
"""

import argparse
import json

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import skinning, transforms
from timing import median_ms as timeit


def copy_bandwidth(nbytes: int = 512 * 2**20, repeats: int = 5) -> float:
    """Bytes moved (read + write) per second by `dst.copy_(src)` on a large float32 tensor."""
    src = torch.ones(nbytes // 4)
    dst = torch.empty_like(src)
    ms = timeit(lambda: dst.copy_(src), repeats)
    return 2 * nbytes / (ms * 1e-3)


def make_inputs(S: int, B=8, n=4, m=15, C=4, requires_grad=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    bind = torch.rand(B, C, S, S, generator=g)
    weights = torch.softmax(3 * torch.randn(B, m, S, S, generator=g), 1)
    theta = 0.4 * torch.randn(B, n, m, generator=g)
    d = 0.1 * S * torch.randn(B, n, m, 2, generator=g)
    c = torch.full((B, n, m, 2), S / 2.0)
    T = transforms.compose(transforms.rigid(0 * theta, d[..., 0], d[..., 1]), transforms.rotation_about(theta, c))
    if requires_grad:
        bind.requires_grad_(True)
        weights.requires_grad_(True)
    return bind, weights, T


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    args = ap.parse_args(argv)
    B, n, m, C = 8, 4, 15, 4
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, B={B} n={n} m={m} C={C}")
    bw = copy_bandwidth()
    print(f"copy bandwidth: {bw / 1e9:.1f} GB/s (read + write)")
    result = {"threads": torch.get_num_threads(), "copy_bandwidth_gbs": round(bw / 1e9, 2)}
    for S in args.sizes:
        bind, weights, T = make_inputs(S, B, n, m, C, requires_grad=True)
        tinv = transforms.invert(T).requires_grad_(True)  # (training needs the gradient of all three)
        # one character shared by the batch (the per-character regime): bind and weights of batch 1
        bind1, weights1 = bind[:1].detach().clone().requires_grad_(True), weights[:1].detach().clone().requires_grad_(True)
        for layout in skinning.EQ32_LAYOUTS:
            for shared, (b, w) in ((False, (bind, weights)), (True, (bind1, weights1))):

                def fwdbwd():
                    out = skinning.render_eq32(b, w, tinv, layout=layout)
                    out.square().mean().backward()

                ms = timeit(fwdbwd, args.repeats)
                print(f"S={S:4d} Eq. 3.2 {layout:10s} fwd+bwd {ms:8.2f} ms" + (" (one bind image shared by the batch)" if shared else ""))
                if layout == "stacked":  # the default
                    result[f"eq32_fwdbwd_ms_{S}" + ("_shared" if shared else "")] = round(ms, 2)
        with torch.no_grad():
            fwd = timeit(lambda: skinning.render_eq32(bind, weights, tinv, check=False), args.repeats)
            lbs = timeit(lambda: skinning.render_lbs(bind, weights, T, supersample=1), args.repeats)
            lbs_auto = timeit(lambda: skinning.render_lbs(bind, weights, T), args.repeats)
            dqs = timeit(lambda: skinning.render_dqs(bind, weights, T, supersample=1), args.repeats)
        fused_bytes = 4 * (B * C * S * S + B * m * S * S + B * n * C * S * S)
        bound_ms = 1e3 * fused_bytes / bw
        frac = bound_ms / fwd
        print(f"S={S:4d} Eq. 3.2 forward only (no grad) {fwd:8.2f} ms; fused bound {bound_ms:.3f} ms "
              f"({fused_bytes / 2**20:.1f} MiB) -> {100 * frac:.2f} % of bandwidth")
        print(f"S={S:4d} exact LBS splatting (k=1) {lbs:8.2f} ms, auto supersampling {lbs_auto:8.2f} ms, "
              f"DQS (k=1) {dqs:8.2f} ms; Eq. 3.2 fwd / exact LBS = {fwd / lbs:.2f}x")
        result[f"eq32_fwd_ms_{S}"] = round(fwd, 3)
        result[f"exact_lbs_ms_{S}"] = round(lbs, 2)
        result[f"exact_lbs_auto_ms_{S}"] = round(lbs_auto, 2)
        result[f"dqs_ms_{S}"] = round(dqs, 2)
        result[f"bandwidth_fraction_{S}"] = round(frac, 4)
    result["bandwidth_fraction"] = max(v for k, v in result.items() if k.startswith("bandwidth_fraction_"))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
