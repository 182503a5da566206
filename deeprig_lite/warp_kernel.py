"""Eq. 3.2's warp-and-sum as one CPU kernel: the renderer's "fused" layout (`skinning.render_eq32`).

`warp_sum(layers, grid)` is `Σ_j grid_sample(layers_j, grid_j)` (bilinear, zeros outside, align_corners=False) with its
gradients for the layers and the grid, computed in one pass over the output pixels (`warp_sum.cpp`, built on first use by
`torch.utils.cpp_extension` and cached by torch under ~/.cache/torch_extensions). The stacked layout writes the m moved
layers (B·n·m·H·W samples of 4 channels), sums them, and in the backward expands the gradient back over them and scatters it
with grid_sample's kernel; this one keeps a pixel's sum in registers and gives each thread its own copy of the layers'
gradient (results/benchmarks.md: fwd+bwd 30 against 55 ms for one character's 32 poses at 64²).

Where it cannot run (no C++ compiler, not float32 on the CPU, not 4 channels), `usable` says so and the renderer uses
grid_sample: the same samples, other float rounding (~1e-6). `DEEPRIG_KERNEL=0` turns it off (`config.KERNEL`).
"""

import functools
import warnings
from pathlib import Path

import torch

from . import config


@functools.lru_cache(maxsize=1)
def _extension():
    """The compiled kernel, or None where it cannot be built (warned once)."""
    if not config.KERNEL:
        return None
    try:
        from torch.utils.cpp_extension import load

        return load("deeprig_warp_sum", [str(Path(__file__).with_name("warp_sum.cpp"))], extra_cflags=["-O3", "-march=native"], verbose=False)
    except Exception as e:  # no compiler, no headers, no ninja: the renderer falls back to grid_sample
        warnings.warn(f"the fused Eq. 3.2 kernel could not be built ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                      "rendering with grid_sample instead (same result, slower)", stacklevel=2)
        return None


def usable(layers: torch.Tensor) -> bool:
    """Whether `warp_sum` can render these layers `(N, m, C, H, W)`: float32, on the CPU, C = 4 (RGBA), and the kernel built."""
    return layers.dtype == torch.float32 and layers.device.type == "cpu" and layers.shape[2] == 4 and _extension() is not None


class _WarpSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx, layers, grid):
        layers_cl = layers.permute(0, 1, 3, 4, 2).contiguous()  # (N, m, H, W, 4)
        grid = grid.contiguous()
        ctx.save_for_backward(layers_cl, grid)
        return _extension().forward(layers_cl, grid).permute(0, 3, 1, 2)  # (N, 4, Ho, Wo), a channels-last view

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        layers_cl, grid = ctx.saved_tensors
        g_layers, g_grid = _extension().backward(grad_out.permute(0, 2, 3, 1).contiguous(), layers_cl, grid)
        return g_layers.permute(0, 1, 4, 2, 3), g_grid  # (N, m, 4, H, W), (N, m, Ho, Wo, 2)


def warp_sum(layers: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """`Σ_j bilinear(layers[:, j], grid[:, j])`: layers `(N, m, 4, H, W)`, grid `(N, m, Ho, Wo, 2)` normalised (x, y)
    -> `(N, 4, Ho, Wo)`, differentiable in both (once). Check `usable(layers)` first."""
    if layers.ndim != 5 or grid.ndim != 5 or grid.shape[:2] != layers.shape[:2] or grid.shape[-1] != 2:
        raise ValueError(f"layers must be (N, m, 4, H, W) and grid (N, m, Ho, Wo, 2) with the same N and m, got "
                         f"{tuple(layers.shape)} and {tuple(grid.shape)}")
    if grid.dtype != layers.dtype:
        raise ValueError(f"layers and grid must have one dtype, got {layers.dtype} and {grid.dtype}")
    return _WarpSum.apply(layers, grid)
