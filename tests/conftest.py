import os

os.environ.setdefault("DEEPRIG_SMOKE", "1")

import deeprig_lite  # noqa: E402,F401  (thread policy before torch is imported by the tests)
