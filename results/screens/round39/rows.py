"""Round 39: the paired screen's rows (`paired_screen.sh`'s logs: each run's last line is the benchmark's JSON), one per run.

    python rows.py WORK > ../round39_screen.jsonl"""

import json
import sys
from pathlib import Path

for log in sorted(Path(sys.argv[1]).glob("*.log")):
    arm, tag = log.stem.split("_")
    paint, seed = tag.rstrip("0123456789"), int(tag[len(tag.rstrip("0123456789")):])
    lines = [line for line in log.read_text().splitlines() if line.startswith("{")]
    if not lines:
        continue
    r = json.loads(lines[-1])
    prefix = "" if paint == "parts" else f"{paint}_"  # the benchmark names Dataset A's own paint without one
    keep = {k: v for k, v in r.items() if k.startswith(f"{prefix}character") or k in ("minutes", "threads")}
    print(json.dumps({"renderer": arm, "paint": paint, "seed": seed, "character": seed + 7, "steps": r[f"{prefix}character_steps"][0],
                      **keep}))
