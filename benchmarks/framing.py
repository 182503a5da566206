"""Does a character's weights depend on where it sits on its canvas? Part mIoU in the picture's own frame, the reader of
`deeprig_lite.images` against the one it replaced (pad to a square, shrink it whole to S).

    python benchmarks/framing.py --run RUN_DIR [--characters 24] [--paint parts]

Held-out Dataset A characters (a seed no training stream uses) are drawn on canvases as people have them: as in
training (S × S), three times larger off-centre, smaller than in training on a large canvas, on a wide strip, and as a
JPEG on a white background (no alpha). The ground-truth parts go with them (nearest-neighbour), so each reader's weights
are scored where the picture is: Hungarian part mIoU (`metrics.part_metrics`) of their argmax on the character's pixels.
Ends with one JSON line.
"""

import argparse
import io
import json

import deeprig_lite  # noqa: F401  (thread policy before torch)
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from deeprig_lite import characters, images, metrics, runs

# name: (scale of the S-pixel frame, canvas width, height, where the frame's top-left goes, as JPEG on white)
CASES = {"as in training": (1, None, None, (0, 0), False),
         "3x, off-centre": (3, 600, 400, (380, 10), False),
         "0.6x on 400x400": (0.6, 400, 400, (40, 300), False),
         "2x on a 1000x160 strip": (2, 1000, 160, (700, 16), False),
         "3x JPEG on white": (3, 300, 260, (40, 40), True)}


def draw(rgba: np.ndarray, parts: np.ndarray, case) -> tuple:
    """`(file bytes, parts (H, W))` of a character on its canvas."""
    scale, W, H, (x, y), jpeg = case
    S = rgba.shape[0]
    side = int(round(S * scale))
    if W is None:
        return _png(Image.fromarray(rgba)), parts
    img = Image.fromarray(rgba).resize((side, side), Image.NEAREST)
    lab = np.asarray(Image.fromarray(parts.astype(np.int32)).resize((side, side), Image.NEAREST))
    canvas = Image.new("RGBA", (W, H), (0, 0, 0, 0))
    canvas.paste(img, (x, y))
    full = -np.ones((H, W), np.int64)
    full[y:y + side, x:x + side] = np.where(np.asarray(img)[..., 3] > 0, lab, -1)[:H - y, :W - x]
    if jpeg:
        white = Image.new("RGB", (W, H), (255, 255, 255))
        white.paste(canvas, (0, 0), canvas)
        buf = io.BytesIO()
        white.save(buf, format="JPEG", quality=92)
        return buf.getvalue(), full
    return _png(canvas), full


def _png(img) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def before(rig, data: bytes, S: int) -> torch.Tensor:
    """The replaced reader: the file as RGBA (no alpha: opaque), padded to a square, shrunk whole to S; its weights
    brought back to the picture by the same square. `(m, H, W)`."""
    img = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA")).astype(np.float32) / 255
    x = torch.as_tensor(img).permute(2, 0, 1)[None]
    x = torch.cat([x[:, :3] * x[:, 3:], x[:, 3:]], 1)
    h, w = x.shape[-2:]
    side = max(h, w)
    pad = ((side - w) // 2, side - w - (side - w) // 2, (side - h) // 2, side - h - (side - h) // 2)
    x = F.interpolate(F.pad(x, pad), size=(S, S), mode="bilinear", antialias=True, align_corners=False).clamp(0, 1)
    wts = metrics.learned_weights(rig, x)
    up = F.interpolate(wts, size=(side, side), mode="bilinear", align_corners=False)[0]
    return up[:, pad[2]:pad[2] + h, pad[0]:pad[0] + w]


def now(rig, data: bytes, S: int, framing: dict) -> torch.Tensor:
    framed = images.frame(images.read(data), S, framing)
    w = metrics.learned_weights(rig, framed.bind)[0]
    H = framed.picture.shape[0]
    return torch.cat([framed.weights_rows(w, r, min(H, r + images.STRIP)) for r in range(0, H, images.STRIP)], 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--characters", type=int, default=24)
    ap.add_argument("--paint", default="parts", choices=list(characters.PAINTS))
    ap.add_argument("--seed", type=int, default=77_777)
    args = ap.parse_args(argv)
    rig, cfg = runs.load_run(args.run)
    framing = runs.framing(args.run, cfg)
    S = cfg.size
    sample = characters.generate(args.characters, characters.CharacterConfig(size=S, paint=args.paint), seed=args.seed)
    scores = {name: {"before": [], "now": []} for name in CASES}
    for i in range(args.characters):
        rgba, parts = images.straight_rgba(sample["bind"][i]), sample["parts"][i].numpy()
        for name, case in CASES.items():
            data, truth = draw(rgba, parts, case)
            truth = torch.as_tensor(truth)
            scores[name]["before"].append(metrics.part_metrics(before(rig, data, S), truth, P=len(characters.PART_NAMES))["part_miou"])
            scores[name]["now"].append(metrics.part_metrics(now(rig, data, S, framing), truth, P=len(characters.PART_NAMES))["part_miou"])
    print(f"run {args.run} ({S}x{S}, m = {cfg.m}), {args.characters} held-out characters in the {args.paint} paint; part mIoU in "
          f"the picture's own frame, mean (worst):")
    print(f"{'picture':>24} {'before':>16} {'now':>16}")
    result = {}
    for name, s in scores.items():
        b, n = np.array(s["before"]), np.array(s["now"])
        print(f"{name:>24} {b.mean():9.3f} ({b.min():.3f}) {n.mean():9.3f} ({n.min():.3f})")
        result[name] = {"before": round(float(b.mean()), 4), "now": round(float(n.mean()), 4)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
