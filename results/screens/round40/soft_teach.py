# Round 40 (results/rig_quality.md): the event's closing with soft targets, replayed on kept rigs: Network A re-taught
# the rig's own labels with each one-hot channel averaged over a (2r+1)² window (soft at the boundaries), then Network B
# refitted; against Network B refitted alone. Held-out L2 on the file's test split, part mIoU where there is ground truth.
import copy, glob, json, os, sys
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import deeprig_lite, torch, torch.nn.functional as F
from deeprig_lite import runs, training, grouping, procedure, metrics, config as runtime
runtime.setup_torch(int(os.environ.get("T", "2")))
STEPS = int(os.environ.get("EXTRA", "300"))


def soft_teach(net_a, bind, labels, radius, steps=grouping.TEACH_STEPS, lr=grouping.TEACH_LR):
    fg = grouping._inside(bind)[0]
    m = net_a.config.m
    soft = F.avg_pool2d(procedure.one_hot(labels, m), 2 * radius + 1, 1, radius, count_include_pad=False)[0]  # (m, S, S)
    target = soft.permute(1, 2, 0)[fg]  # (F, m)
    opt = torch.optim.Adam(net_a.parameters(), lr=lr)
    with torch.enable_grad():
        for _ in range(steps):
            z = net_a.weight_logits(net_a.logits(bind)[:, :m], bind)[0].permute(1, 2, 0)[fg]
            loss = -(target * F.log_softmax(z, -1)).sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()


for d in sys.argv[1:]:
    run = (glob.glob(d + "/character_*/") or [d])[0]
    rig, cfg = runs.load_run(run)
    data = training.Batches(cfg)
    test = training.stack_of(data.test)
    batches = lambda k: training.stack_of(data.batch(k))
    bind = test[:1, 0]

    def figures(r):
        with torch.no_grad():
            out = r.procedure(test)
            f = {"mse": round(float(procedure.l2(out.output, test[:, 1:])), 7)}
            if data.has_gt:
                f["part_miou"] = round(training.part_quality(out.weights, data.test)["part_miou"], 4)
        return f

    row = {"run": d.split("/")[-1], "kept": figures(rig)}
    labels = procedure.labels(grouping.rig_weights(rig, bind))
    for radius in (0, 1, 2):
        r = copy.deepcopy(rig)
        if radius:
            soft_teach(r.net_a, bind, labels, radius)
        grouping.refit_network_b(r, batches, 100_000, steps=STEPS)
        row[f"soft{radius}"] = figures(r)
    print(json.dumps(row), flush=True)
