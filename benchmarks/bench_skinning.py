"""Benchmark the skinning core: Eq. 3.2 layouts (fwd+bwd), exact LBS image rendering, and the fraction
of this machine's memory bandwidth the Eq. 3.2 renderer reaches.

    python benchmarks/bench_skinning.py [--repeats 10] [--sizes 64 128]

Batch B=8, n=4 targets, m=15 joints, RGBA. The layouts are timed on random opaque images (where the "sparse" layout
renders "stacked": every layer-pixel counts) and on Dataset A characters on their transparent canvas, as training meets
them: with uniform weights (the start of training) and with weights as sharp as a trained rig's (each pixel's part's
channel, blurred over one pixel, through a softmax: 1-3 % of the layer-pixels above `skinning.SPARSE_BELOW`, where
Network A in a per-character run gives 6-12 %). The bandwidth is measured in the same run by a large tensor copy (bytes
read + bytes written per second). The "fused bound" is the time a single pass would need that reads the bind image and
weights once and writes the n outputs once; the fraction reported is bound / measured forward time of the default layout
on the opaque images (and, as `bandwidth_fraction_S_sparse`, of the sparse layout on the characters). Ends with one JSON line.
"""

import argparse
import json

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import characters, skinning, transforms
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


def character_inputs(S: int, B=8, seed=0) -> tuple:
    """B Dataset A characters `(bind (B, 4, S, S), tinv (B, 4, 15, 2, 3))` and their weights at the start of training
    (uniform) and as sharp as a trained rig's, each `(B, 15, S, S)`."""
    d = characters.generate(B, characters.CharacterConfig(size=S), seed=seed)
    ideal = characters.idealised_weights(d["parts"])  # (B, P, S, S) one-hot, the background its nearest part's
    sharp = torch.softmax(12 * torch.nn.functional.avg_pool2d(ideal, 3, 1, 1, count_include_pad=False), 1)
    return d["bind"], transforms.invert(d["target_transforms"]), torch.full_like(ideal, 1 / ideal.shape[1]), sharp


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
        bind_c, tinv_c, uniform, sharp = character_inputs(S, B)
        for name, w0 in (("uniform", uniform), ("sharp", sharp)):
            fill = float(skinning.sparse_support(bind_c, w0).float().mean())
            for shared in (False, True):
                w = (w0[:1] if shared else w0).clone().requires_grad_(True)
                b = bind_c[:1] if shared else bind_c
                t = tinv_c.clone().requires_grad_(True)
                for layout in ("stacked", "sparse"):

                    def fwdbwd():
                        skinning.render_eq32(b, w, t, layout=layout, composite="normalized").square().mean().backward()

                    ms = timeit(fwdbwd, args.repeats)
                    print(f"S={S:4d} Eq. 3.2 {layout:10s} fwd+bwd {ms:8.2f} ms, Dataset A characters, {name} weights "
                          f"({100 * fill:.1f} % of the layer-pixels above {skinning.SPARSE_BELOW:g})" + (", one shared" if shared else ""))
                    result[f"eq32_fwdbwd_ms_{S}_{name}_{layout}" + ("_shared" if shared else "")] = round(ms, 2)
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
        with torch.no_grad():  # the sparse layout's forward on the characters with sharp weights, against the same bound
            fwd_sparse = timeit(lambda: skinning.render_eq32(bind_c, sharp, tinv_c, layout="sparse", check=False), args.repeats)
        print(f"S={S:4d} Eq. 3.2 sparse forward only, Dataset A characters, sharp weights {fwd_sparse:8.2f} ms "
              f"-> {100 * bound_ms / fwd_sparse:.2f} % of bandwidth")
        result[f"eq32_fwd_ms_{S}_sharp_sparse"] = round(fwd_sparse, 3)
        result[f"bandwidth_fraction_{S}_sparse"] = round(bound_ms / fwd_sparse, 4)
    result["bandwidth_fraction"] = max(result[f"bandwidth_fraction_{S}"] for S in args.sizes)  # the dense forward's
    print(json.dumps(result))


if __name__ == "__main__":
    main()
