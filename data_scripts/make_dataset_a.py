"""Make a Dataset A file (procedural characters, thesis Algorithm 1): same as `deeprig-lite make-dataset a`.

    python data_scripts/make_dataset_a.py --samples 500 --size 64 --n 4 --alpha 35 --coupling 0 \\
        --background none --seed 0 --out data/dataset_a.npz
"""

import sys

from deeprig_lite.cli import main

if __name__ == "__main__":
    sys.exit(main(["make-dataset", "a", *sys.argv[1:]]))
