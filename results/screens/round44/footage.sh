# Round 44: the pose2sim footage file (data_scripts/make_dataset_b.py --pose2sim, 200 samples at 64²), 5 minutes, m = 15,
# from the parts-paint stream's rig (--start STREAM_RUN) and from scratch, paired; a second draw with SEED=1.
#   SEED=0 bash footage.sh DATA.npz STREAM_RUN OUT_DIR   (rows: results/screens/round44_footage.jsonl)
SEED=${SEED:-0}
for v in start scratch; do
  extra=""; [ $v = start ] && extra="--start $2"
  python -m deeprig_lite train --data "$1" --out "$3/footage${SEED}_$v" --m 15 --max-minutes 5 --seed "$SEED" --quiet $extra
done
