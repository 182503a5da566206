#!/bin/bash
# Round 40 (issue 36): the shipped per-character recipe before (BASE: a checkout of 5492453, Network B refitted 100 steps
# after the motion event) and after (NEW: up to 400, rendered sparse, in the time the rounds leave), the same character,
# paired, at once, one thread each, 10 minutes. Rows: results/screens/round40_e2e.jsonl (rows.py there).
# BASE=DIR NEW=DIR WORK=DIR ./paired_screen.sh clothed:13 mono:14 ...
BASE=${BASE:?a checkout of the commit before}
NEW=${NEW:-$(cd "$(dirname "$0")/../../.." && pwd)}
WORK=${WORK:-screen}
mkdir -p $WORK
for pair in "$@"; do
  paint=${pair%%:*}; seed=${pair##*:}
  for arm in base new; do
    code=$NEW; [ $arm = base ] && code=$BASE
    out=$WORK/${arm}_${paint}${seed}
    [ -f $out.log ] && grep -q "per character" $out.log && continue
    PYTHONPATH=$code DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE python $code/benchmarks/rig_quality.py --regimes character \
      --characters 1 --character-paints $paint --seed $seed --minutes 10 --set threads=1 --out $out > $out.log 2>&1 &
  done
  wait
done
