# One-off figure of round 37 (results/own_character/pose2sim_prior.png). python footage_figure.py FILE.npz OUT.png name=RUN ...
"""The pose2sim footage's bind frame and the labels of three rigs: the stream prior (never trained on it), the shipped
per-character run, and that run started from the prior (Adam 1e-4, no re-seeding)."""
import sys
import deeprig_lite  # noqa
import torch
from deeprig_lite import dataset, procedure, runs, viz
data, out, rigs = sys.argv[1], sys.argv[2], sys.argv[3:]
bind = dataset.to_tensors(dataset.load(data), [0])["bind"]
panels, titles = [viz.to_display(bind[0])], ["bind frame"]
for spec in rigs:
    label, path = spec.split("=")
    rig, _ = runs.load_run(path)
    with torch.no_grad():
        w = rig.attachment_weights(bind)
    panels.append(viz.colorize_weights(procedure.hard_weights(w)[0], bind[0, 3]))
    titles.append(label)
fig, _ = viz.image_grid(panels, titles, ncols=len(panels), size=2.4)
fig.savefig(out, dpi=100, bbox_inches="tight")
print("wrote", out)
