"""Make a Dataset B file from real footage (thesis Algorithm 2): same as `deeprig-lite make-dataset b`.

    python data_scripts/make_dataset_b.py --video clip.mp4 --batches batches.json --out data/b.npz --size 64

The pose2sim recipe (real video of one person in a lab, static camera, BSD-3-Clause):

    pip install --no-deps pose2sim
    python data_scripts/make_dataset_b.py --pose2sim --out data/dataset_b_pose2sim.npz
"""

import sys
from pathlib import Path

from deeprig_lite.cli import main


def pose2sim_video() -> Path:
    import importlib.util

    spec = importlib.util.find_spec("Pose2Sim")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("pose2sim is not installed: pip install --no-deps pose2sim")
    path = Path(list(spec.submodule_search_locations)[0]) / "Demo_SinglePerson" / "videos" / "cam01.mp4"
    if not path.exists():
        raise SystemExit(f"pose2sim is installed but {path} is missing")
    return path


if __name__ == "__main__":
    argv = sys.argv[1:]
    if "--pose2sim" in argv:
        argv.remove("--pose2sim")
        # 100 frames at 60 fps; a static camera: subtraction of the motion-aware background plate (the
        # person's torso stays near the middle for most of the clip, so the plain median would keep it);
        # the moving person is the largest component (the person standing still at the left becomes background)
        argv = ["--video", str(pose2sim_video()), "--method", "median", "--batch", "50", "45", "45", "200", *argv]
    sys.exit(main(["make-dataset", "b", *argv]))
