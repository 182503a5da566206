#!/bin/bash
# per character end to end (motion event on), 5 minutes: A one process of two threads, B the library's two processes
# of one thread (4 + 4 samples a step); the dev tree's code (round 41's processes) for both
cd /work/main/results/screens/round41
M=${MIN:-5}
for c in ${CHARS:-clothed13 mono14 parts4}; do
  D=/tmp/r37/data/$c.npz
  for arm in A B; do
    out=/tmp/r41/e2e/${c}_$arm; rm -rf $out
    if [ $arm = A ]; then P=1; else P=2; fi
    PYTHONPATH=/tmp/r41/dev OMP_WAIT_POLICY=PASSIVE python ddp.py --data $D --out $out --minutes $M --threads 2 --batch 8 --motion 1 --seed ${SEED:-0} --processes $P 2>&1 | grep '^{'
  done
done
