#!/bin/bash
# alternating A (one process, two threads) and B (two processes of one thread, 4 samples each), 2 minutes each
cd /work/main/results/screens/round41
D=${DATA-/tmp/r37/data/clothed13.npz}
M=${MIN:-2}
for arm in A B B A; do
  out=/tmp/r41/ddp/${arm}_$RANDOM; rm -rf $out
  if [ $arm = A ]; then
    OMP_WAIT_POLICY=PASSIVE python ddp.py ${D:+--data $D} --out $out --minutes $M --threads 2 --batch 8
  else
    OMP_WAIT_POLICY=PASSIVE python -m torch.distributed.run --nproc_per_node=2 --master_port=$((29500 + RANDOM % 1000)) ddp.py ${D:+--data $D} --out $out --minutes $M --threads 1 --batch 4 2>&1 | grep '^{'
  fi
done
