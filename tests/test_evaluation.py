import numpy as np
import pytest
import torch

from deeprig_lite import baselines, metrics, rigging
from deeprig_lite import characters as ch


@pytest.fixture(scope="module")
def sample():
    return ch.generate(6, ch.CharacterConfig(size=64), seed=5, return_state=True)


def test_perfect_and_permuted_weights_score_one(sample):
    ideal = ch.idealised_weights(sample["parts"])
    r = metrics.evaluate_weights(ideal, sample, poses=0)
    assert r["part_miou"] == 1.0 and r["grouped_channels"] == 0 and r["split_parts"] == 0
    perm = ideal[:, torch.randperm(15, generator=torch.Generator().manual_seed(0))]
    assert metrics.evaluate_weights(perm, sample, poses=0)["part_miou"] == 1.0


def test_one_character_s_rows_are_scored_once_with_the_figures_of_every_row(sample, monkeypatch):
    one = ch.generate(4, ch.CharacterConfig(size=64), seed=2, same_character=True)  # one bind image, four poses
    weights = torch.softmax(3 * torch.randn(1, 15, 64, 64, generator=torch.Generator().manual_seed(0)), 1).expand(4, -1, -1, -1)
    calls = []
    part_metrics = metrics.part_metrics
    monkeypatch.setattr(metrics, "part_metrics", lambda *a, **k: (calls.append(1), part_metrics(*a, **k))[1])
    shared = metrics.evaluate_weights(weights, one, poses=0)
    assert len(calls) == 1  # one character: its rows are scored once
    first = metrics.evaluate_weights(weights[:1], {**one, "bind": one["bind"][:1], "parts": one["parts"][:1]}, poses=0)
    assert shared == pytest.approx(first, rel=1e-12)  # ... and give the figures of every row
    other = weights.clone()
    other[2] = other[2, torch.randperm(15, generator=torch.Generator().manual_seed(1))].roll(5, -1)  # one row differs
    calls.clear()
    mixed = metrics.evaluate_weights(other, one, poses=0)
    assert len(calls) == 4 and mixed["part_miou"] != shared["part_miou"]


def test_two_parts_merged_are_one_grouped_channel_and_cost_the_expected_iou(sample):
    ideal = ch.idealised_weights(sample["parts"][:1])
    merged = ideal.clone()
    merged[:, 4] += merged[:, 5]  # the left hand joins the left forearm's channel
    merged[:, 5] = 0
    r = metrics.part_metrics(merged[0], sample["parts"][0])
    assert r["grouped_channels"] == 1 and r["split_parts"] == 0
    parts = sample["parts"][0]
    a4, a5 = (parts == 4).sum().item(), (parts == 5).sum().item()
    # forearm matched to the merged channel: IoU a4 / (a4 + a5); the hand gets an empty channel: 0
    expected = (13 + a4 / (a4 + a5) + 0) / 15
    assert r["part_miou"] == pytest.approx(expected, abs=1e-6)


def test_split_and_disconnected_channels(sample):
    parts = sample["parts"][0]
    ideal = ch.idealised_weights(parts[None])[0]
    split = ideal.clone()
    chest = parts == 1
    ys, xs = torch.nonzero(chest, as_tuple=True)
    left = torch.zeros_like(chest)
    left[ys[xs < xs.float().mean()], xs[xs < xs.float().mean()]] = True
    split[1][left] = 0
    split[0][left] = 1  # half the chest goes to the pelvis channel
    r = metrics.part_metrics(split, parts)
    assert r["split_parts"] >= 1
    both_hands = ideal.clone()
    both_hands[5] += both_hands[8]
    both_hands[8] = 0
    assert metrics.part_metrics(both_hands, parts)["disconnected_channels"] == 1  # Fig. 5-1


def test_weight_properties_and_reconstruction(sample):
    ideal = ch.idealised_weights(sample["parts"][:1])[0]
    p = metrics.weight_properties(ideal, sample["bind"][0, 3])
    assert p["pou_error"] < 1e-6 and p["influences"] == 1.0 and p["unused_channels"] == 0
    sig = torch.full((15, 64, 64), 0.5)
    assert metrics.weight_properties(sig, sample["bind"][0, 3])["pou_error"] == pytest.approx(6.5)
    t = sample["targets"][:2]
    r = metrics.reconstruction(t, t)
    assert r["mse"] < 1e-10 and r["ssim"] == pytest.approx(1.0) and r["psnr"] > 90
    r2 = metrics.reconstruction(torch.zeros_like(t), t)
    assert r2["psnr"] < 20 and r2["ssim"] < 0.9


def test_rig_error_is_zero_for_the_idealised_weights_and_grows_for_bad_ones(sample):
    ideal = ch.idealised_weights(sample["parts"][:3])
    sub = {k: (v[:3] if torch.is_tensor(v) and v.shape[0] == 6 else v) for k, v in sample.items() if k != "state"}
    state = {g: {k: v[:3] for k, v in sample["state"][g].items()} for g in ("geom", "app")}
    r = metrics.evaluate_weights(ideal, sub, poses=3, state=state, extend=False)
    assert r["disp_mean"] == 0 and r["rig_psnr"] == pytest.approx(r["ideal_psnr"]) and r["rig_psnr"] > 20
    assert r["rig_psnr_hard"] == pytest.approx(r["rig_psnr"])  # one-hot already
    blurred = torch.nn.functional.avg_pool2d(ideal, 9, 1, 4)
    blurred = blurred / blurred.sum(1, keepdim=True)
    rb = metrics.evaluate_weights(blurred, sub, poses=3, state=state, extend=False)
    assert rb["disp_mean"] > 0.3 and rb["rig_psnr"] < r["rig_psnr"]
    # the blur's largest channel is the part away from the thin tips: the cut-out rig wins most of it back
    assert rb["rig_psnr"] + 1 < rb["rig_psnr_hard"] <= r["rig_psnr"] + 1e-6


def test_extended_weights_copy_the_nearest_opaque_pixel_and_mend_a_scrambled_edge(sample):
    alpha = sample["bind"][:3, 3]
    ideal = ch.idealised_weights(sample["parts"][:3])
    g = torch.Generator().manual_seed(0)
    edge = alpha <= 0.5  # (3, S, S): the soft edge and the canvas
    scrambled = torch.where(edge[:, None], torch.nn.functional.one_hot(torch.randint(0, 15, alpha.shape, generator=g), 15)
                            .permute(0, 3, 1, 2).float(), ideal)
    ext = rigging.extend_weights(scrambled, alpha)
    torch.testing.assert_close(ext[~edge[:, None].expand_as(ext)], scrambled[~edge[:, None].expand_as(ext)])  # opaque: kept
    ys, xs = torch.nonzero(~edge[0], as_tuple=True)
    for y, x in ((0, 0), (63, 10), (30, 63)):  # a canvas pixel takes the weights of its nearest opaque pixel
        d = (ys - y) ** 2 + (xs - x) ** 2
        nearest = [(int(a), int(b)) for a, b in zip(ys[d == d.min()], xs[d == d.min()])]
        assert any(torch.equal(ext[0, :, y, x], scrambled[0, :, a, b]) for a, b in nearest)
    torch.testing.assert_close(rigging.extend_weights(scrambled[0], alpha[0]), ext[0])  # one character
    sub = {k: (v[:3] if torch.is_tensor(v) and v.shape[0] == 6 else v) for k, v in sample.items() if k != "state"}
    state = {k: {f: v[:3] for f, v in sample["state"][k].items()} for k in ("geom", "app")}
    raw = metrics.evaluate_weights(scrambled, sub, poses=3, state=state, extend=False)
    mended = metrics.evaluate_weights(scrambled, sub, poses=3, state=state)
    assert raw["part_miou"] == mended["part_miou"] == 1.0  # the labels inside are the same
    assert mended["rig_psnr"] > raw["rig_psnr"] + 1 and mended["rig_psnr"] > mended["ideal_psnr"] - 0.3
    with pytest.raises(ValueError, match="does not match"):
        rigging.extend_weights(scrambled, alpha[0])


def test_bone_heat_is_a_partition_of_unity_and_one_on_its_own_bone(sample):
    i = 0
    parts, joints = sample["parts"][i].numpy(), sample["joints"][i].numpy()
    w = baselines.baseline_weights("bone_heat", joints, sample["parents"], parts, sample["bind"][i, 3])
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(0), torch.ones(64, 64), atol=1e-5, rtol=0)
    bones = baselines.bones_from_skeleton(joints, sample["parents"], parts)
    dist = baselines.bone_distances(bones, 64, 64)
    core = 0
    for j in range(15):  # pixels on bone j and >= 2 px from every other bone: the bone's core
        others = np.delete(dist, j, 0).min(0)
        on = (dist[j] < 0.5) & (others > 2) & (parts >= 0)
        if on.any():
            assert w[j][torch.as_tensor(on)].min() > 0.95, j
            core += 1
    assert core >= 12
    for method in ("nearest_bone", "inverse_distance"):
        wb = baselines.baseline_weights(method, joints, sample["parents"], parts)
        torch.testing.assert_close(wb.sum(0), torch.ones(64, 64), atol=1e-5, rtol=0)


def test_joints_and_hierarchy_recovered_from_idealised_weights(sample):
    ideal = ch.idealised_weights(sample["parts"])
    errs = []
    for i in range(6):
        alpha = sample["bind"][i, 3]
        parents = rigging.hierarchy_from_weights(ideal[i], alpha, root=0)
        assert parents.tolist() == ch.PARENTS.tolist()
        J = rigging.joints_from_weights(ideal[i], parents, alpha)
        errs.append((J - sample["joints"][i]).norm(dim=-1))
    per_part = torch.stack(errs).mean(0)
    assert per_part.max() <= 1.5, per_part
    # Algorithm 3 as printed does not divide by the channel's mass: it returns sums, not positions
    thesis = rigging.algorithm3_as_written(ideal[0].permute(2, 1, 0).numpy())
    assert np.abs(thesis).max() > 64
    cent = rigging.weighted_centroids(ideal[0], sample["bind"][0, 3])
    assert (cent >= 0).all() and (cent < 64).all()


def test_pivots_from_transforms_recover_the_joint():
    from deeprig_lite import transforms as tf

    pivot = torch.tensor([20.0, 30.0])
    T = torch.stack([torch.stack([tf.identity(), tf.rotation_about(torch.tensor(a), pivot)]) for a in (0.3, -0.5, 0.9)])
    est = rigging.pivots_from_transforms(tf.invert(T), np.array([-1, 0]))
    torch.testing.assert_close(est[1], pivot, atol=1e-3, rtol=0)


def test_rig_from_weights_poses_and_animations_decode(tmp_path, sample):
    import imageio.v3 as iio

    ideal = ch.idealised_weights(sample["parts"][:1])[0]
    rig = rigging.Rig.from_weights(sample["bind"][0], ideal, root=0, names=ch.PART_NAMES)
    assert rig.skeleton.parents[0] == -1 and all(p < j for j, p in enumerate(rig.skeleton.parents) if j)
    order = [ch.PART_NAMES.index(n) for n in rig.skeleton.names]
    alpha = sample["bind"][0, 3]
    torch.testing.assert_close(rig.weights, rigging.extend_weights(ideal, alpha)[order])  # the rig's weights: extended
    raw = rigging.Rig.from_weights(sample["bind"][0], ideal, root=0, names=ch.PART_NAMES, extend=False)
    torch.testing.assert_close(raw.weights, ideal[order])
    assert not torch.equal(raw.weights, rig.weights)
    torch.testing.assert_close(rig.weights[:, alpha > 0.5], raw.weights[:, alpha > 0.5])
    frames = rig.render(torch.zeros(3, 15))
    torch.testing.assert_close(frames, sample["bind"][:1].expand(3, 4, 64, 64), atol=2e-3, rtol=0)
    walk = rigging.walk_cycle(rig.skeleton.names, frames=6)
    imgs = rig.render(walk)
    for suffix in ("gif", "mp4"):
        path = rigging.write_animation(imgs, tmp_path / f"walk.{suffix}")
        back = iio.imread(path, index=None)
        assert back.shape[0] == 6, (suffix, back.shape)
    dis = rig.render_dissected(walk[:2])
    assert dis.shape == (2, 15, 4, 64, 64)


def test_figures_colour_each_channel_as_its_matched_part_and_mark_the_unmatched_grey(sample):
    from deeprig_lite import viz

    parts = sample["parts"][0]
    ideal = ch.idealised_weights(sample["parts"][:1])[0]  # (15, S, S)
    perm = torch.randperm(15, generator=torch.Generator().manual_seed(0))
    w = torch.cat([ideal[perm], torch.zeros(2, *ideal.shape[1:])])  # channels permuted, and two empty ones: m = 17
    colours, unmatched = viz.matched_palette(w, parts)
    pal = viz.part_palette(15)
    assert colours.shape == (17, 3) and unmatched == [15, 16]
    np.testing.assert_array_equal(colours[:15], pal[perm.numpy()])  # channel c holds part perm[c]: its colour
    assert np.ptp(colours[15:], axis=1).max() < 1e-6 and not np.allclose(colours[15], colours[16])  # greys, two of them
    # the weights drawn in matched colours and the ground truth drawn in the part palette are the same picture
    alpha = sample["bind"][0, 3]
    np.testing.assert_allclose(viz.colorize_weights(w, alpha, colours), viz.colorize_parts(parts, alpha), atol=1e-5)
    # adjacent parts are far apart in colour (the chest and the upper arms, a forearm and its hand)
    adjacent = [(j, int(p)) for j, p in enumerate(ch.PARENTS) if p >= 0]
    assert min(np.linalg.norm(pal[a] - pal[b]) for a, b in adjacent) > 0.4
    with pytest.raises(ValueError, match="colours must be"):
        viz.colorize_weights(w, alpha, colours[:3])
