"""Benchmark Network A, Network B and a whole training step (B=8, n=4, m=15) at 64² and 128².

    python benchmarks/bench_networks.py [--repeats 5]

A training step = Procedure A (both networks + the Eq. 3.2 renderer), the L2 loss, backward and
an Adam update, for both Network B designs (`regress`, the thesis's; `keypoints`, the default recipe's).
Network A inference is one RGBA character, no grad, beside bone heat's solve for the same character.
Then the default rig (the `parts` recipe) as a user gets it: its weights of one new character (superpixels and band
included, cold) at 64² and 128², the colour regions' vote that a trained rig adds where the colours name the parts, and a
training step at 64² with the batch's superpixels timed apart.
Ends with one JSON line holding `step_ms_64`, `step_ms_128`, `network_a_infer_ms_128`, `rig_infer_ms_64`,
`rig_infer_ms_128`, `rig_vote_ms_64`, `rig_vote_ms_128`, `step_ms_64_parts`.
"""

import argparse
import json

import deeprig_lite  # noqa: F401  (thread policy before torch)
import torch

from deeprig_lite import networks, procedure
import timing
from timing import median_ms


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128])
    args = ap.parse_args(argv)
    B, n, m = 8, 4, 15
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, B={B} n={n} m={m}")
    torch.manual_seed(0)
    net_a, net_b = networks.NetworkA(m=m), networks.NetworkB(m=m, n=n, seed=0)
    net_k = networks.make_network_b(m=m, n=n, design="keypoints", seed=0)
    print(f"parameters: Network A {networks.count_parameters(net_a):,}, Network B {networks.count_parameters(net_b):,} "
          f"(keypoint design {networks.count_parameters(net_k):,})")
    opt = torch.optim.Adam([*net_a.parameters(), *net_b.parameters()], lr=2.2e-4)
    opt_k = torch.optim.Adam([*net_a.parameters(), *net_k.parameters()], lr=1e-3)
    result = {"threads": torch.get_num_threads()}
    for S in args.sizes:
        stack = torch.rand(B, n + 1, 4, S, S)

        def a_step():
            net_a(stack[:, 0]).square().mean().backward()

        def b_step():
            net_b(stack).square().mean().backward()

        def train_step():
            opt.zero_grad(set_to_none=True)
            loss, _, _ = procedure.training_loss(net_a, net_b, stack)
            loss.backward()
            opt.step()

        def train_step_k():
            opt_k.zero_grad(set_to_none=True)
            loss, _, _ = procedure.training_loss(net_a, net_k, stack)
            loss.backward()
            opt_k.step()

        a_ms, b_ms, step = median_ms(a_step, args.repeats), median_ms(b_step, args.repeats), median_ms(train_step, args.repeats)
        step_k = median_ms(train_step_k, args.repeats)
        print(f"S={S:4d}: Network A fwd+bwd {a_ms:7.1f} ms, Network B fwd+bwd {b_ms:7.1f} ms, training step {step:7.1f} ms "
              f"({1e3 / step:.1f} steps/s); with the keypoint Network B {step_k:7.1f} ms ({1e3 / step_k:.1f} steps/s)")
        result.update({f"network_a_fwdbwd_ms_{S}": round(a_ms, 2), f"network_b_fwdbwd_ms_{S}": round(b_ms, 2),
                       f"step_ms_{S}": round(step, 2), f"step_keypoints_ms_{S}": round(step_k, 2)})
    net_a.eval()
    from deeprig_lite import baselines, characters

    for S in (64, 128):
        d = characters.generate(1, characters.CharacterConfig(size=S), seed=0)
        one = d["bind"]
        with torch.inference_mode():
            infer = median_ms(lambda: net_a(one), 5 * args.repeats, warmup=5)
        heat = median_ms(lambda: baselines.baseline_weights("bone_heat", d["joints"][0], d["parents"], d["parts"][0], d["bind"][0, 3]),
                         args.repeats, warmup=1)
        print(f"S={S:4d}: Network A inference, one image {infer:.2f} ms; bone heat (given the skeleton) {heat:.2f} ms "
              f"-> Network A {heat / infer:.1f}x faster")
        result[f"network_a_infer_ms_{S}"] = round(infer, 2)
        result[f"bone_heat_ms_{S}"] = round(heat, 2)
    # the default rig (the `parts` recipe: superpixel pooling and the band's re-cut) as `deeprig-lite weights` runs it, cold:
    # each call a character it has not seen, so its superpixels are found in the call
    from deeprig_lite import metrics, networks as nets, recipes, refinement
    from deeprig_lite.model import RigModel

    for S in (64, 128):
        cfg = recipes.TrainConfig(size=S, m=m, n=n).resolved()
        rig = RigModel(cfg).eval()
        pool = iter(characters.generate(5 * args.repeats + 2, characters.CharacterConfig(size=S), seed=1)["bind"])
        with torch.inference_mode():
            cold = median_ms(lambda: metrics.learned_weights(rig, next(pool)[None]), 5 * args.repeats, warmup=2)
        print(f"S={S:4d}: the default rig's weights of one new character (superpixels and band included) {cold:.2f} ms")
        result[f"rig_infer_ms_{S}"] = round(cold, 2)
        # the colour regions' vote runs where the reading passes, which an untrained rig's weights do not: timed apart on a
        # rig that found the parts (the character's true parts), the reading included
        d = characters.generate(5 * args.repeats + 2, characters.CharacterConfig(size=S), seed=1)
        found = iter(zip(d["bind"], characters.idealised_weights(d["parts"])))

        def voted():
            bind, w = next(found)
            if refinement.colour_names_parts(bind[None], w[None])["names_parts"][0]:
                refinement.region_vote(bind[None], w[None])

        with torch.inference_mode():
            vote = median_ms(voted, 5 * args.repeats, warmup=2)
        print(f"S={S:4d}: the colour regions' vote on it where the colours name its parts, the reading included {vote:.2f} ms")
        result[f"rig_vote_ms_{S}"] = round(vote, 2)
    # a training step of the default rig at 64² as the trainer takes it: the batch's superpixels are found on the prefetch
    # thread (timed apart), the step pools over them, renders with the normalised composite, backward, Adam
    parts_step, batch, cfg = timing.parts_step(64, B=B, n=n, m=m)
    segments_ms = median_ms(lambda: nets.bind_segments(batch["bind"], cfg.a_segments), args.repeats, warmup=1)
    step_parts = median_ms(parts_step, args.repeats)
    print(f"S=  64: a training step of the default rig {step_parts:.1f} ms ({1e3 / step_parts:.1f} steps/s); the batch's "
          f"superpixels {segments_ms:.1f} ms on the prefetch thread")
    result.update(step_ms_64_parts=round(step_parts, 2), batch_superpixels_ms_64=round(segments_ms, 2))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
