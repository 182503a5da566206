# round 40 (results/benchmarks.md): ms a step of per-character training resumed from a run's half-way checkpoint; PROF=1 / SHAPES=1 add profiles; MALLOPT=1 raises glibc's mmap and trim thresholds
"""Profile per-character training steps from a half-trained rig (sharp weights), two threads."""
import os, sys, time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if os.environ.get("MALLOPT"):
    import ctypes
    libc = ctypes.CDLL("libc.so.6")
    print("mallopt", libc.mallopt(-3, 1 << 30), libc.mallopt(-1, 2**30))
import deeprig_lite
import torch
from deeprig_lite import recipes, training, config as runtime
from deeprig_lite.model import RigModel
runtime.setup_torch(int(os.environ.get("T", "2")))
ckp = sys.argv[1]
layout = sys.argv[2] if len(sys.argv) > 2 else "sparse"
ck = torch.load(ckp, weights_only=False)
c = dict(ck["config"]); c["reseed"] = recipes.Reseeding(**c["reseed"]); c["events"] = recipes.Events(**c["events"])
cfg = recipes.TrainConfig(**c).resolved()
data = training.Batches(cfg)
rig = RigModel(cfg, in_channels=4).to(memory_format=torch.channels_last)
rig.load_state_dict(ck["model"])
opt = torch.optim.Adam(rig.parameters(), lr=cfg.lr); opt.load_state_dict(ck["optimizer"])
from deeprig_lite import procedure
def step(k):
    b = data.batch(k)
    stack = training.stack_of(b)
    loss, terms, out = procedure.training_loss(rig.net_a, rig.net_b, stack, composite=rig.composite, layout=layout)
    opt.zero_grad(set_to_none=True); loss.backward(); opt.step()
for k in range(10): step(k)
t0 = time.perf_counter()
for k in range(10, 160): step(k)
print(layout, "ms/step", (time.perf_counter() - t0) / 150 * 1e3, "threads", torch.get_num_threads())
if os.environ.get("PROF"):
    with torch.profiler.profile() as prof:
        for k in range(60, 80): step(k)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25, max_name_column_width=45))
if os.environ.get("SHAPES"):
    with torch.profiler.profile(record_shapes=True, with_stack=False) as prof:
        for k in range(80, 90): step(k)
    print(prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=40, max_name_column_width=30, max_shapes_column_width=90))
