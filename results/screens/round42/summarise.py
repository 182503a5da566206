"""Round 42: each replayed rig's part mIoU change by the colour events, which judges keep it (K) and the seconds; then the
means per paint (a declined rig counts as 0).
    python summarise.py ../round42_colour_events.jsonl"""
import json
import sys

rows = [json.loads(line) for f in sys.argv[1:] for line in open(f)]
for r in rows:
    d = r["miou_after"] - r["miou_before"]
    verdict = " ".join(f"{k} {'K' if r[k + '_after'] < r[k + '_before'] else '.'}" for k in ("j60", "j200", "jr"))
    print(f"{r['name']:40s} {d:+.3f} {verdict}  events {r['events_seconds']}s j60 {r['j60_seconds']}s j200 {r['j200_seconds']}s "
          f"refit {r['refit_seconds']}s  L2 x1e3 {r['mse_before'] * 1e3:.2f} -> {r['mse_after'] * 1e3:.2f}, refitted "
          f"{r['mse_refit_before'] * 1e3:.2f} -> {r['mse_refit_after'] * 1e3:.2f}")
for p in ("parts", "clothed", "mono"):
    rs = [r for r in rows if p in r["name"]]
    if not rs:
        continue
    out = [p, len(rs), "unjudged %+.3f" % (sum(r["miou_after"] - r["miou_before"] for r in rs) / len(rs))]
    for k in ("j60", "j200", "jr"):
        g = [(r["miou_after"] - r["miou_before"]) if r[k + "_after"] < r[k + "_before"] else 0 for r in rs]
        out.append(f"{k} {sum(g) / len(g):+.3f} ({sum(r[k + '_after'] < r[k + '_before'] for r in rs)} kept)")
    print(*out)
