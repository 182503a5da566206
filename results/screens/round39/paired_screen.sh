#!/bin/bash
# Round 39 (issue 40): the shipped per-character recipe before (BASE: a checkout of the commit before, e.g. a `git worktree`
# of 3354838, the dense "stacked" training renderer) and after (this checkout: the "sparse" one), the same character, paired,
# at once, one thread each, 10 minutes.
# BASE=DIR WORK=DIR ./paired_screen.sh clothed:6 mono:7 ...
BASE=${BASE:?a checkout of the commit before}
WORK=${WORK:-screen}
NEW=$(cd "$(dirname "$0")/../../.." && pwd)
mkdir -p $WORK
for pair in "$@"; do
  paint=${pair%%:*}; seed=${pair##*:}
  for arm in dense sparse; do
    code=$NEW; [ $arm = dense ] && code=$BASE
    out=$WORK/${arm}_${paint}${seed}
    [ -f $out.log ] && grep -q "per character" $out.log && continue
    PYTHONPATH=$code DEEPRIG_THREADS=1 OMP_WAIT_POLICY=PASSIVE python $code/benchmarks/rig_quality.py --regimes character \
      --characters 1 --character-paints $paint --seed $seed --minutes 10 --set threads=1 --out $out > $out.log 2>&1 &
  done
  wait
done
