#!/bin/bash
# Round 40: the pose2sim footage's per-character run (round 37's file), before and after, paired, one thread each, 10 minutes
for arm in base new; do
  PYTHONPATH=/tmp/r40/$arm DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE python -m deeprig_lite train --data /tmp/r37/b_pose2sim.npz \
    --max-minutes 10 --seed 0 --out /tmp/r40/screen/${arm}_footage --quiet > /tmp/r40/screen/${arm}_footage.out 2>&1 &
done
wait
