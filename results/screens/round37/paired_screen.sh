#!/bin/bash
# paired, at once, one thread each: cold (the shipped per-character recipe) and gentle (start_from the parts-paint stream
# prior, Adam at 1e-4, no re-seeding), the same character
# (needs the library at commit a48a2d5, which had TrainConfig.start_from)
# PRIOR=RUN_DIR WORK=DIR ./paired_screen.sh clothed:6 mono:7 ...
PRIOR=${PRIOR:?the stream prior's run directory}
WORK=${WORK:-screen}
BENCH=$(cd "$(dirname "$0")/../../../benchmarks" && pwd)
mkdir -p $WORK
for pair in "$@"; do
  paint=${pair%%:*}; seed=${pair##*:}
  for arm in cold gentle; do
    extra=""; [ $arm = gentle ] && extra="start_from=$PRIOR lr=0.0001 reseed.every=0"
    out=$WORK/${arm}_${paint}${seed}
    [ -f $out.log ] && grep -q "per character" $out.log && continue
    DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE python $BENCH/rig_quality.py --regimes character --characters 1 \
      --character-paints $paint --seed $seed --minutes 10 --set threads=1 $extra --out $out > $out.log 2>&1 &
  done
  wait
done
