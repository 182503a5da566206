"""deeprig-lite: unsupervised 2D attachment weights after the thesis *Deep Rigging* (Johnson, 2020).

Importing the package applies the thread policy of `config` (before torch is imported)."""

from . import config  # noqa: F401  (first: sets OMP_WAIT_POLICY before torch loads)

config.setup_torch()

__version__ = "0.1.0"
