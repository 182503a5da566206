"""The `.npz` sample format shared by Dataset A and Dataset B, its loader and validator, and the torch
datasets over a fixed file (the stream of fresh Dataset A characters is `characters.StreamingDatasetA`).

Schema (version 1). N samples, n targets, S x S pixels, P ground-truth parts:

| key | dtype | shape | meaning |
|---|---|---|---|
| `bind` | uint8 | (N, S, S, 4) | bind image, straight (not premultiplied) RGBA |
| `targets` | uint8 | (N, n, S, S, 4) | target images, straight RGBA |
| `meta` | str (0-d) | () | JSON: `schema_version`, `generator`, `params`, `seed`, ... |
| `parts` | int16 | (N, S, S) | optional ground truth: bind part labels, -1 background |
| `target_parts` | int16 | (N, n, S, S) | per-target part labels |
| `target_transforms` | float32 | (N, n, P, 2, 3) | per-part rigid maps bind -> target, pixels |
| `joints` | float32 | (N, P, 2) | bind joint pivots, pixel (x, y) |
| `parents` | int | (P,) | skeleton parents, -1 for the root |
| `part_names` | str | (P,) | part names |

The ground-truth keys come all together or not at all (Dataset B has none). In memory the library
uses premultiplied float images `(…, 4, S, S)` in [0, 1]; `to_tensors` converts.
"""

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

SCHEMA_VERSION = 1
GT_KEYS = ("parts", "target_parts", "target_transforms", "joints", "parents", "part_names")


# --------------------------------------------------------------------------------------------------
# conversions


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """Premultiplied float `(…, 4, H, W)` -> straight uint8 `(…, H, W, 4)`."""
    x = images.detach().cpu().float().clamp(0, 1)
    a = x[..., 3:4, :, :]
    rgb = torch.where(a > 1e-6, x[..., :3, :, :] / a.clamp_min(1e-6), torch.zeros_like(x[..., :3, :, :]))
    out = torch.cat([rgb.clamp(0, 1), a], -3).movedim(-3, -1)
    return (out * 255 + 0.5).to(torch.uint8).numpy()


def from_uint8(images: np.ndarray) -> torch.Tensor:
    """Straight uint8 `(…, H, W, 4)` -> premultiplied float `(…, 4, H, W)`."""
    x = torch.as_tensor(np.asarray(images)).float().div_(255).movedim(-1, -3)
    return torch.cat([x[..., :3, :, :] * x[..., 3:4, :, :], x[..., 3:4, :, :]], -3)


# --------------------------------------------------------------------------------------------------
# validation


def validate(arrays: dict, source: str = "dataset") -> dict:
    """Check `arrays` against the schema; raise ValueError saying precisely what is wrong. Returns meta."""
    def fail(msg):
        raise ValueError(f"{source}: {msg}")

    for key in ("bind", "targets", "meta"):
        if key not in arrays:
            fail(f"missing key {key!r} (have: {', '.join(sorted(arrays)) or 'nothing'})")
    bind, targets = arrays["bind"], arrays["targets"]
    if bind.dtype != np.uint8:
        fail(f"'bind' must be uint8, got {bind.dtype}")
    if targets.dtype != np.uint8:
        fail(f"'targets' must be uint8, got {targets.dtype}")
    if bind.ndim != 4 or bind.shape[-1] != 4 or bind.shape[1] != bind.shape[2]:
        fail(f"'bind' must be (N, S, S, 4), got {bind.shape}")
    N, S = bind.shape[0], bind.shape[1]
    if N < 1:
        fail("no samples (N = 0)")
    if S < 16:
        fail(f"image side S = {S} is below the minimum of 16")
    if targets.ndim != 5 or targets.shape[0] != N or targets.shape[2:] != (S, S, 4):
        fail(f"'targets' must be (N={N}, n, {S}, {S}, 4), got {targets.shape}")
    n = targets.shape[1]
    if n < 1:
        fail("no target images per sample (n = 0)")
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as e:
        fail(f"'meta' is not valid JSON ({e})")
    if not isinstance(meta, dict) or meta.get("schema_version") != SCHEMA_VERSION:
        fail(f"'meta' must be a JSON object with schema_version {SCHEMA_VERSION}, got {str(arrays['meta'])[:80]!r}")
    present = [k for k in GT_KEYS if k in arrays]
    if present and len(present) != len(GT_KEYS):
        fail(f"ground truth is incomplete: has {present}, missing {[k for k in GT_KEYS if k not in arrays]}")
    if present:
        parents = np.asarray(arrays["parents"])
        P = parents.shape[0] if parents.ndim == 1 else -1
        expect = {
            "parts": (np.int16, (N, S, S)),
            "target_parts": (np.int16, (N, n, S, S)),
            "target_transforms": (np.float32, (N, n, P, 2, 3)),
            "joints": (np.float32, (N, P, 2)),
        }
        if P < 1:
            fail(f"'parents' must be a 1-D array, got shape {parents.shape}")
        if not np.issubdtype(parents.dtype, np.integer):
            fail(f"'parents' must be integers, got {parents.dtype}")
        for key, (dt, shape) in expect.items():
            a = arrays[key]
            if a.dtype != dt:
                fail(f"{key!r} must be {np.dtype(dt).name}, got {a.dtype}")
            if a.shape != shape:
                fail(f"{key!r} must have shape {shape}, got {a.shape}")
        if np.asarray(arrays["part_names"]).shape != (P,):
            fail(f"'part_names' must have shape ({P},), got {np.asarray(arrays['part_names']).shape}")
        lo, hi = int(arrays["parts"].min()), int(arrays["parts"].max())
        if lo < -1 or hi >= P:
            fail(f"'parts' labels must lie in [-1, {P - 1}], found [{lo}, {hi}]")
        if not np.isfinite(arrays["target_transforms"]).all():
            fail("'target_transforms' contains non-finite values")
    return meta


def load(path) -> dict:
    """Load and validate a dataset file; returns a dict of numpy arrays plus `meta` (a dict)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no dataset file at {path}")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError, EOFError ...
        raise ValueError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from e
    meta = validate(arrays, str(path))
    arrays["meta"] = meta
    return arrays


def save(path, arrays: dict, meta: dict) -> Path:
    """Validate and write `arrays` (+ `meta`) to `path` atomically (temporary file, then rename)."""
    path = Path(path)
    meta = {"schema_version": SCHEMA_VERSION, **meta}
    arrays = {k: v for k, v in arrays.items() if k != "meta"}
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    validate(arrays, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp.npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def arrays_from_samples(samples: dict) -> dict:
    """A `characters.generate` result (premultiplied tensors) -> schema arrays (no meta)."""
    out = {"bind": to_uint8(samples["bind"]), "targets": to_uint8(samples["targets"])}
    if "parts" in samples:
        out.update(
            parts=samples["parts"].numpy().astype(np.int16),
            target_parts=samples["target_parts"].numpy().astype(np.int16),
            target_transforms=samples["target_transforms"].numpy().astype(np.float32),
            joints=samples["joints"].numpy().astype(np.float32),
            parents=np.asarray(samples["parents"], dtype=np.int64),
            part_names=np.asarray(samples["part_names"], dtype=str),
        )
    return out


def to_tensors(arrays: dict, index=slice(None)) -> dict:
    """Schema arrays (or a slice of them) -> the library's tensors: premultiplied float `bind (N, 4, S, S)`,
    `targets (N, n, 4, S, S)`, and the ground truth as tensors when present."""
    out = {"bind": from_uint8(arrays["bind"][index]), "targets": from_uint8(arrays["targets"][index])}
    if "parts" in arrays:
        out["parts"] = torch.as_tensor(arrays["parts"][index].astype(np.int64))
        out["target_parts"] = torch.as_tensor(arrays["target_parts"][index].astype(np.int64))
        out["target_transforms"] = torch.as_tensor(arrays["target_transforms"][index])
        out["joints"] = torch.as_tensor(arrays["joints"][index])
        out["parents"] = torch.as_tensor(np.asarray(arrays["parents"]))
        out["part_names"] = [str(s) for s in arrays["part_names"]]
    return out


# --------------------------------------------------------------------------------------------------
# torch datasets


class StackDataset(torch.utils.data.Dataset):
    """Samples of a dataset file (path or loaded arrays), optionally a subset of indices.

    Item i: dict with `bind (4, S, S)`, `targets (n, 4, S, S)` premultiplied floats, and `parts`,
    `target_parts`, `target_transforms`, `joints` when the file has ground truth."""

    def __init__(self, source, indices=None):
        self.arrays = load(source) if isinstance(source, (str, Path)) else source
        self.meta = self.arrays["meta"]
        N = self.arrays["bind"].shape[0]
        self.indices = np.arange(N) if indices is None else np.asarray(indices)
        self.has_gt = "parts" in self.arrays
        self.size, self.n = self.arrays["bind"].shape[1], self.arrays["targets"].shape[1]

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, i):
        t = to_tensors(self.arrays, self.indices[i])
        t.pop("parents", None)
        t.pop("part_names", None)
        return t


def split_indices(N: int, test_fraction: float = 0.1, seed: int = 0) -> tuple:
    """A seeded train/test split of N samples: `(train_indices, test_indices)`, test at least 1."""
    if not 0 < test_fraction < 1:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    if N < 2:
        raise ValueError(f"need at least 2 samples to split, got {N}")
    perm = np.random.default_rng(seed).permutation(N)
    k = max(1, int(round(N * test_fraction)))
    return np.sort(perm[k:]), np.sort(perm[:k])
