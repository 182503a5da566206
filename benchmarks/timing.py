"""The timing helpers of the benchmark scripts: a median time, and a training step of the default rig to time."""

import time


def median_ms(fn, repeats: int, warmup: int = 2) -> float:
    """Median wall time of `fn()` in milliseconds, after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def parts_step(S: int, B: int = 8, n: int = 4, m: int = 15, seed: int = 2):
    """A training step of the default (`parts`) rig at side S on one streamed batch, as the trainer takes it: channels-last
    networks, the batch's superpixels already found (the prefetch thread's work), Procedure A with the normalised
    composite, backward, Adam. Returns `(step, batch, cfg)`; `step()` runs one."""
    import torch

    from deeprig_lite import characters, networks, recipes, training
    from deeprig_lite.model import RigModel

    cfg = recipes.TrainConfig(size=S, m=m, n=n, batch_size=B).resolved()
    rig = RigModel(cfg).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(rig.parameters(), lr=cfg.lr)
    batch = characters.generate(B, characters.CharacterConfig(size=S, n=n), seed=seed)
    stack = training.stack_of(batch)  # (B, n+1, 4, S, S)
    rig.net_a.use_segments(stack[:, 0], networks.bind_segments(batch["bind"], cfg.a_segments))

    def step():
        opt.zero_grad(set_to_none=True)
        loss, _, _ = rig(stack, regularizer=cfg.regularizer, generator=torch.Generator().manual_seed(0))
        loss.backward()
        opt.step()

    return step, batch, cfg
