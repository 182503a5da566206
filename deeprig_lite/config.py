"""Run-time configuration read once: the smoke switch, the thread policy and the device.

`SMOKE` comes from the environment variable `DEEPRIG_SMOKE=1` (reduced sizes for CI); notebooks and
scripts pick their sizes from it in one place. Importing this module before torch also applies the
CPU thread policy measured on the 2-core development machine (see `benchmarks/bench_threads.py`):

- `OMP_WAIT_POLICY=PASSIVE`: with 2 threads on a busy machine OpenMP's busy-waiting made training
  steps up to 20x slower; passive waiting costs nothing measurable on an idle machine. It only has
  an effect when set before torch is imported, so `deeprig_lite/__init__.py` imports this first.
- `THP_MEM_ALLOC_ENABLE=1`: transparent huge pages for torch's CPU allocator (20-25 % faster steps
  at 128^2 here).
- the number of intra-op threads is set explicitly (`DEEPRIG_THREADS`, default: the cores this
  process may use), since torch's own default was seen as 1 and as 2 on the same machine.

Either variable can be overridden by setting it yourself before importing deeprig_lite.
"""

import os
import sys
import warnings

# the wait policy is read by OpenMP when torch loads; after that, setting it changes nothing
WAIT_POLICY_APPLIED: bool = "torch" not in sys.modules or os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")


def _flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() not in ("", "0", "false", "no", "off")


SMOKE: bool = _flag("DEEPRIG_SMOKE")  # reduced sizes everywhere (CI, quick looks)


def available_cores() -> int:
    """Cores this process may run on (respects taskset/cgroup affinity where the OS exposes it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def default_threads() -> int:
    """`DEEPRIG_THREADS` if set, else every available core."""
    value = os.environ.get("DEEPRIG_THREADS", "").strip()
    if value:
        n = int(value)
        if n < 1:
            raise ValueError(f"DEEPRIG_THREADS must be a positive integer, got {value!r}")
        return n
    return available_cores()


def setup_torch(threads: int | None = None) -> int:
    """Set torch's intra-op thread count explicitly and return it.

    Call it once at the start of a script or notebook (the library calls it on import)."""
    import torch

    n = default_threads() if threads is None else int(threads)
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {threads!r}")
    torch.set_num_threads(n)
    if not WAIT_POLICY_APPLIED and n > 1:
        warnings.warn(
            "torch was imported before deeprig_lite, so OMP_WAIT_POLICY=PASSIVE could not take effect; "
            "import deeprig_lite first (or export OMP_WAIT_POLICY=PASSIVE) to avoid slow steps on a busy machine",
            stacklevel=2,
        )
    return n


def device(prefer: str | None = None):
    """`torch.device`: `prefer` if given, else CUDA when present, else CPU."""
    import torch

    if prefer:
        return torch.device(prefer)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
