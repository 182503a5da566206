# round 40 (results/benchmarks.md): the sparse renderer's nearest-pixel lookup, its parts timed, against integer indexing and a strided grid
import os, time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import deeprig_lite, torch, torch.nn.functional as F
from deeprig_lite import recipes, training, config as runtime, skinning
from deeprig_lite.model import RigModel
runtime.setup_torch(2)
ck = torch.load("/tmp/r39/screen/sparse_clothed13/character_0_clothed/checkpoints/branch-0003630.pt", weights_only=False)
c = dict(ck["config"]); c["reseed"] = recipes.Reseeding(**c["reseed"]); c["events"] = recipes.Events(**c["events"])
cfg = recipes.TrainConfig(**c).resolved()
data = training.Batches(cfg); rig = RigModel(cfg, 4); rig.load_state_dict(ck["model"]); rig.eval()
stack = training.stack_of(data.batch(0))
with torch.no_grad():
    w = rig.net_a(stack[:1, 0]); tinv = rig.net_b(stack)
bind = stack[:1, 0]; B, n, m = tinv.shape[:3]; tinv = tinv.reshape(1, B * n, m, 2, 3)
H = W = 64; C = 4; n = B * n; L = m
support = skinning.sparse_support(bind, w)
base = skinning._pixel_base(H, W, bind.dtype, bind.device)
tinv_jn = tinv.transpose(1, 2).reshape(L * n, 2, 3)
def old():
    near = F.max_pool2d(F.pad(support.to(bind.dtype), (2, 2, 2, 2)), 3, 1).view(L, 1, H + 2, W + 2)
    s = torch.tensor([2 / (W + 2), 2 / (H + 2)], dtype=bind.dtype)
    th = tinv_jn * s[:, None]; th[..., 2] += 1.5 * s - 1
    grid = torch.mm(th.view(-1, 3), base).view(L, n, 2, H * W).transpose(2, 3).reshape(L, n * H, W, 2)
    hit = F.grid_sample(near, grid, mode="nearest", align_corners=False)
    return hit.view(-1).nonzero().squeeze(1)
def new():
    near = F.max_pool2d(F.pad(support.to(bind.dtype), (2, 2, 2, 2)), 3, 1).view(-1) > 0  # (L·(H+2)·(W+2),)
    th = tinv_jn.clone(); th[..., 2] += 1.5   # round(u) + 1 = floor(u + 1.5)
    p = torch.mm(th.view(-1, 3), base).floor_().to(torch.int32).view(L, n, 2, H * W)  # (L, n, 2, H·W)
    ix, iy = p[:, :, 0], p[:, :, 1]
    ok = (ix >= 0) & (ix <= W + 1) & (iy >= 0) & (iy <= H + 1)
    flat = (iy * (W + 2) + ix).masked_fill_(~ok, 0) + (torch.arange(L, dtype=torch.int32) * ((H + 2) * (W + 2)))[:, None, None]
    hit = near[flat] & ok
    return hit.view(-1).nonzero().squeeze(1)
a, b = old(), new()
print(len(a), len(b), torch.equal(a, b) if len(a) == len(b) else "differ", support.float().mean())
for f in (old, new, old, new):
    for _ in range(3): f()
    t0 = time.perf_counter()
    for _ in range(20): f()
    print(f.__name__, (time.perf_counter() - t0) / 20 * 1e3, "ms")
near = F.max_pool2d(F.pad(support.to(bind.dtype), (2, 2, 2, 2)), 3, 1).view(L, 1, H + 2, W + 2)
s = torch.tensor([2 / (W + 2), 2 / (H + 2)], dtype=bind.dtype)
th = tinv_jn * s[:, None]; th[..., 2] += 1.5 * s - 1
def T(name, f, k=20):
    for _ in range(3): r = f()
    t0 = time.perf_counter()
    for _ in range(k): r = f()
    print(name, round((time.perf_counter() - t0) / k * 1e3, 2), "ms"); return r
T("pool", lambda: F.max_pool2d(F.pad(support.to(bind.dtype), (2, 2, 2, 2)), 3, 1))
g0 = T("mm", lambda: torch.mm(th.view(-1, 3), base))
g1 = T("transpose", lambda: g0.view(L, n, 2, H * W).transpose(2, 3).reshape(L, n * H, W, 2))
baseT = base.T.contiguous()
T("mm direct (HW,3)x(3,2Ln)", lambda: torch.mm(baseT, th.view(-1, 3).T))
T("bmm layout", lambda: torch.matmul(baseT[None], th.transpose(1, 2)))
hit = T("nearest", lambda: F.grid_sample(near, g1, mode="nearest", align_corners=False))
T("nonzero", lambda: hit.view(-1).nonzero())
hb = hit.view(-1) > 0
T("nonzero bool", lambda: hb.nonzero())
g2 = g0.view(L, n, 2, H * W).permute(0, 1, 3, 2)
hit2 = T("nearest strided grid", lambda: F.grid_sample(near, g2, mode="nearest", align_corners=False))
print("same", torch.equal(hit2.view(-1), hit.view(-1)))
T("old total", old); 
def new2():
    near = F.max_pool2d(F.pad(support.to(bind.dtype), (2, 2, 2, 2)), 3, 1).view(L, 1, H + 2, W + 2)
    s = torch.tensor([2 / (W + 2), 2 / (H + 2)], dtype=bind.dtype)
    th = tinv_jn * s[:, None]; th[..., 2] += 1.5 * s - 1
    grid = torch.mm(th.view(-1, 3), base).view(L, n, 2, H * W).permute(0, 1, 3, 2)
    hit = F.grid_sample(near, grid, mode="nearest", align_corners=False)
    return hit.view(-1).nonzero().squeeze(1)
print(torch.equal(new2(), old()))
T("new2 total", new2); T("old total", old); T("new2 total", new2)
