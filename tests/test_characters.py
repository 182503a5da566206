import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from deeprig_lite import characters as ch
from deeprig_lite import transforms as tf


@pytest.fixture(scope="module")
def batch():
    return ch.generate(12, ch.CharacterConfig(size=64, n=4), seed=3)


def test_shapes_and_hierarchy(batch):
    assert batch["bind"].shape == (12, 4, 64, 64) and batch["targets"].shape == (12, 4, 4, 64, 64)
    assert batch["target_transforms"].shape == (12, 4, 15, 2, 3) and batch["joints"].shape == (12, 15, 2)
    names = batch["part_names"]
    par = lambda child: names[int(batch["parents"][names.index(child)])]
    assert par("l_hand") == "l_forearm" and par("l_forearm") == "l_upper_arm" and par("l_upper_arm") == "chest"
    assert par("r_foot") == "r_shin" and par("r_shin") == "r_thigh" and par("r_thigh") == "pelvis"
    assert par("head") == "chest" and par("chest") == "pelvis" and int(batch["parents"][0]) == -1
    # every part is visible in the bind pose, and the bind pose overlaps little: the label map
    # keeps >= 80 % of every part's own area (the rest is hidden under caps of neighbours)
    for j in range(15):
        assert (batch["parts"] == j).sum((1, 2)).min() > 3


def test_deterministic_by_seed():
    cfg = ch.CharacterConfig(size=32, n=2)
    a, b, c = ch.generate(3, cfg, seed=7), ch.generate(3, cfg, seed=7), ch.generate(3, cfg, seed=8)
    assert torch.equal(a["targets"], b["targets"]) and torch.equal(a["target_parts"], b["target_parts"])
    assert not torch.equal(a["bind"], c["bind"])


def test_labels_agree_with_alpha(batch):
    for img, lab in ((batch["bind"], batch["parts"]), (batch["targets"], batch["target_parts"])):
        alpha = img[..., 3, :, :]
        agree = ((lab >= 0) == (alpha > 0.5)).float().mean()
        assert agree > 0.995, agree
        assert (alpha[lab >= 0] > 0.45).all()


def test_textures_vary_and_sizes_render_32_to_256():
    kinds = ch._sample_appearance(2000, torch.Generator().manual_seed(0))["kind"]
    counts = torch.bincount(kinds.flatten(), minlength=5).float() / kinds.numel()
    assert (counts - 0.2).abs().max() < 0.02  # uniform over the five kinds
    for S in (32, 128, 256):
        d = ch.generate(1, ch.CharacterConfig(size=S, n=1), seed=0)
        frac = (d["parts"] >= 0).float().mean()
        assert 0.05 < frac < 0.4, (S, frac)


def _pulled_back_iou(batch, T):
    """Per part: pull each target's part mask back to the bind pose with transforms T (bind pixel p
    looks at target pixel T p) and compare it with the bind mask where neither pose hides the part
    under another. IoU with a 1-pixel tolerance (labels are whole pixels; at 64² a 1-px boundary
    shift alone costs small parts 20 % of plain IoU). Returns {part: (mean, min)} over samples."""
    S = batch["parts"].shape[-1]
    N, n = batch["target_parts"].shape[:2]
    theta = tf.to_normalized(T, S, S).reshape(-1, 2, 3)
    grid = F.affine_grid(theta, [theta.shape[0], 1, S, S], align_corners=False).view(N, n, 15, S, S, 2)
    tl = batch["target_parts"].float().reshape(N * n, 1, S, S)
    dil = lambda m: F.max_pool2d(m.float().view(N * n, 1, S, S), 3, 1, 1).view(N, n, S, S) > 0
    out = {}
    for j in range(15):
        back = F.grid_sample(tl, grid[:, :, j].reshape(N * n, S, S, 2), mode="nearest", padding_mode="border",
                             align_corners=False).view(N, n, S, S)
        visible = ((back == j) | (back == -1)) & ((batch["parts"] == j) | (batch["parts"] == -1))[:, None]
        a, b = (back == j) & visible, (batch["parts"] == j)[:, None] & visible
        inter = ((a & dil(b)) | (b & dil(a))).sum((2, 3)).float()
        union = (a | b).sum((2, 3)).float()
        ok = union > 6  # the part is on the canvas in this target
        assert ok.float().mean() > 0.8
        iou = inter[ok] / union[ok]
        out[ch.PART_NAMES[j]] = (float(iou.mean()), float(iou.min()))
    return out


def test_moving_target_parts_back_reproduces_the_bind_parts(batch):
    iou = _pulled_back_iou(batch, batch["target_transforms"])
    assert min(m for m, _ in iou.values()) >= 0.95, iou
    # the check can fail: give the left forearm the right one's transform and it no longer matches
    wrong = batch["target_transforms"].clone()
    wrong[:, :, 4] = wrong[:, :, 7]
    assert _pulled_back_iou(batch, wrong)["l_forearm"][0] < 0.8


def _angle(T):
    return torch.atan2(T[..., 1, 0], T[..., 0, 0])


def test_rotation_ranges_are_respected():
    alpha = 30.0
    ang = ch.sample_angles(4000, 1, alpha, 0.0, torch.Generator().manual_seed(0))[:, 0]  # (N, P)
    a = math.radians(alpha)
    limits = {0: a / 3, 1: a / 2, 3: 2 * a, 6: 2 * a}
    for j in range(15):
        lim = limits.get(j, a)
        if j in (9, 12):  # thighs: outward-biased [-a/2, a], sign mirrored per side
            s = 1.0 if j == 9 else -1.0
            assert (s * ang[:, j]).min() >= -a / 2 - 1e-6 and (s * ang[:, j]).max() <= a + 1e-6
            assert (s * ang[:, j]).mean() > 0.1  # biased outward
        else:
            assert ang[:, j].abs().max() <= lim + 1e-6 and ang[:, j].abs().max() > 0.9 * lim
    # the shoulders' triangular distribution: more mass near 0 than a uniform one
    assert (ang[:, 3].abs() < a).float().mean() > 0.7
    # realised transforms: each joint's rotation relative to its parent is its local angle
    d = ch.generate(20, ch.CharacterConfig(size=32, n=2, alpha=alpha), seed=1)
    W = d["target_transforms"]
    for j in range(1, 15):
        rel = _angle(W[:, :, j]) - _angle(W[:, :, int(d["parents"][j])])
        rel = torch.atan2(rel.sin(), rel.cos())
        assert rel.abs().max() <= limits.get(j, a) + 1e-4


def test_coupling_one_makes_distal_parts_rigid_with_their_parents():
    d = ch.generate(10, ch.CharacterConfig(size=32, n=3, coupling=1.0), seed=2)
    W = d["target_transforms"]
    for j in ch.DISTAL:
        torch.testing.assert_close(W[:, :, j], W[:, :, int(d["parents"][j])], atol=1e-4, rtol=0)
    d0 = ch.generate(10, ch.CharacterConfig(size=32, n=3, coupling=0.0), seed=2)
    W0 = d0["target_transforms"]
    assert (W0[:, :, 10] - W0[:, :, 9]).abs().max() > 0.1  # shin moves on its own


def test_distal_scales_only_the_distal_joints_angles_and_the_same_draws():
    base = ch.sample_angles(500, 2, 35.0, 0.0, torch.Generator().manual_seed(4))  # (N, n, P)
    wide = ch.sample_angles(500, 2, 35.0, 0.0, torch.Generator().manual_seed(4), distal=2.0)
    proximal = [j for j in range(ch.P) if j not in ch.DISTAL]
    torch.testing.assert_close(wide[..., proximal], base[..., proximal])
    torch.testing.assert_close(wide[..., ch.DISTAL], 2.0 * base[..., ch.DISTAL])
    assert wide[..., ch.DISTAL].abs().max() > 1.8 * math.radians(35.0)  # up to 2 alpha, not clipped
    # with coupling the two scales multiply
    half = ch.sample_angles(500, 2, 35.0, 0.5, torch.Generator().manual_seed(4), distal=2.0)
    torch.testing.assert_close(half[..., ch.DISTAL], base[..., ch.DISTAL])
    # a rendered character: the foot turns twice as far against its shin, the shin as far against its thigh as before
    d1 = ch.generate(6, ch.CharacterConfig(size=32, n=2), seed=3)
    d2 = ch.generate(6, ch.CharacterConfig(size=32, n=2, distal=2.0), seed=3)
    rel = lambda W, j, p: torch.atan2(torch.sin(_angle(W[:, :, j]) - _angle(W[:, :, p])), torch.cos(_angle(W[:, :, j]) - _angle(W[:, :, p])))
    r1, r2 = rel(d1["target_transforms"], 11, 10), rel(d2["target_transforms"], 11, 10)
    torch.testing.assert_close(r2, torch.atan2(torch.sin(2 * r1), torch.cos(2 * r1)), atol=1e-4, rtol=0)
    torch.testing.assert_close(_angle(d2["target_transforms"][:, :, 9]), _angle(d1["target_transforms"][:, :, 9]), atol=1e-5, rtol=0)
    assert torch.equal(d1["parts"], d2["parts"])  # the bind image does not depend on the poses


def test_backgrounds_fill_the_canvas_and_keep_labels():
    for bg in ("solid", "noise", "image"):
        img = np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8)
        d = ch.generate(2, ch.CharacterConfig(size=32, n=1, background=bg), seed=0, background_image=img)
        assert torch.all(d["bind"][:, 3] == 1)
        assert (d["parts"] >= 0).any() and (d["parts"] == -1).any()
    with pytest.raises(ValueError, match="background_image"):
        ch.generate(1, ch.CharacterConfig(size=32, background="image"))


def test_idealised_weights_are_one_hot_of_the_labels(batch):
    w = ch.idealised_weights(batch["parts"])
    assert w.shape == (12, 15, 64, 64)
    torch.testing.assert_close(w.sum(1), torch.ones(12, 64, 64))
    fg = batch["parts"] >= 0
    assert torch.equal(w.argmax(1)[fg], batch["parts"][fg])
    wz = ch.idealised_weights(batch["parts"], background="zero")
    assert torch.equal(wz.sum(1), fg.float())


@pytest.mark.parametrize("kw,msg", [({"size": 8}, "size S must be >= 16"), ({"n": 0}, "n \\(target poses"),
                                    ({"coupling": 1.5}, "coupling"), ({"distal": -1.0}, "distal .* must be in \\[0, 4\\]"),
                                    ({"background": "sky"}, "background must be")])
def test_bad_configuration(kw, msg):
    with pytest.raises(ValueError, match=msg):
        ch.generate(1, ch.CharacterConfig(**kw))


def test_streaming_is_deterministic_and_fresh_across_workers():
    cfg = ch.CharacterConfig(size=32, n=2)
    s = ch.StreamingDatasetA(batch_size=3, config=cfg, seed=5)
    b0, b1 = s.batch(0), s.batch(1)
    assert not torch.equal(b0["bind"], b1["bind"])  # fresh characters every batch
    assert torch.equal(ch.StreamingDatasetA(3, cfg, seed=5).batch(1)["targets"], b1["targets"])
    assert not torch.equal(ch.StreamingDatasetA(3, cfg, seed=6).batch(0)["bind"], b0["bind"])
    loader = torch.utils.data.DataLoader(s, batch_size=None, num_workers=2)
    got = []
    for k, b in enumerate(loader):
        got.append(b["bind"])
        if k == 3:
            break
    for k in range(4):  # two workers, interleaved back into stream order
        assert torch.equal(got[k], s.batch(k)["bind"])


def test_the_paints_change_the_colours_and_never_the_ground_truth():
    cfg = lambda paint: ch.CharacterConfig(size=48, n=2, paint=paint)
    ref = ch.generate(6, cfg("parts"), seed=4)
    straight = lambda d: d["bind"][:, :3] / d["bind"][:, 3:].clamp_min(1e-3)  # (N, 3, S, S)
    for paint in ch.PAINTS[1:]:
        d = ch.generate(6, cfg(paint), seed=4)
        for k in ("parts", "target_parts", "target_transforms", "joints"):  # the same characters in the same poses
            assert torch.equal(d[k], ref[k]), (paint, k)
        torch.testing.assert_close(d["bind"][:, 3], ref["bind"][:, 3])  # the same silhouettes
        assert not torch.equal(d["bind"], ref["bind"]), paint
    # mono: one colour over the whole character, light shading; the parts paint's parts differ far more
    parts, inside = ref["parts"], ref["bind"][:, 3] > 0.99
    spread = lambda d: torch.stack([straight(d)[i][:, inside[i]].std(1).mean() for i in range(6)]).mean()
    mono = ch.generate(6, cfg("mono"), seed=4)
    assert spread(mono) < 0.06 < spread(ref), (spread(mono), spread(ref))
    # clothed: the shirt covers the chest and the upper arms (same colour up to its texture), the trousers the pelvis and thighs
    clothed = ch.generate(6, cfg("clothed"), seed=4, return_state=True)
    app, names = clothed["state"]["app"], ch.PART_NAMES
    chest, arm, pelvis, thigh = (names.index(k) for k in ("chest", "l_upper_arm", "pelvis", "l_thigh"))
    assert torch.equal(app["colour"][:, chest], app["colour"][:, arm]) and torch.equal(app["colour"][:, pelvis], app["colour"][:, thigh])
    mean = lambda d, i, p: straight(d)[i][:, (parts[i] == p) & inside[i]].mean(1)
    sleeved = [i for i in range(6) if app["cut"][i, arm] == 1]  # the sleeve covers the whole upper arm ...
    assert sleeved and len(sleeved) < 6  # (sleeves of several lengths)
    for i in sleeved:  # ... which is then the shirt's colour, as the chest is (up to the shirt's texture)
        assert (mean(clothed, i, chest) - mean(clothed, i, arm)).abs().max() < 0.15, i
    # mixed: several paints in one batch; every paint is deterministic from the seed
    assert torch.equal(ch.generate(6, cfg("mixed"), seed=4)["bind"], ch.generate(6, cfg("mixed"), seed=4)["bind"])
    with pytest.raises(ValueError, match="paint must be one of"):
        ch.CharacterConfig(paint="oil").validate()


def test_a_dataset_file_made_before_the_paints_is_kept_as_the_parts_paint(tmp_path):
    import json

    from deeprig_lite import dataset

    out = tmp_path / "a.npz"
    ch.make_dataset_a(out, 2, ch.CharacterConfig(size=16, n=1), quiet=True)
    arrays = dict(np.load(out, allow_pickle=False))
    meta = json.loads(str(arrays["meta"]))
    del meta["params"]["paint"]  # the meta of a file made before the option
    dataset.save(out, {k: v for k, v in dataset.load(out).items() if k != "meta"}, meta)
    assert ch.make_dataset_a(out, 2, ch.CharacterConfig(size=16, n=1), quiet=True) == out  # same parameters: kept
    with pytest.raises(ValueError, match="different parameters"):
        ch.make_dataset_a(out, 2, ch.CharacterConfig(size=16, n=1, paint="mono"), quiet=True)
