"""Dataset A (thesis §3.2, Algorithm 1, Fig. 3-3/3-4): procedural 15-bone cartoon characters with ground truth.

Every sample is a new character — random part sizes, a random colour and one of five textures per
part — drawn in its neutral bind pose (identity local rotations, a T-pose whose parts overlap
little) and in n target poses made by forward kinematics from random local rotations. It carries
its ground truth: part-label maps, the per-part rigid transforms bind -> target, the joint pivots.

Rendering is batched in torch: every part is an implicit shape (capsule or rounded box, a signed
distance in its own bind-pose frame) evaluated at inverse-transformed pixel coordinates, so the
texture moves rigidly with the part and edges are anti-aliased over one pixel. Each part is only
evaluated inside a square window around it (all windows together ~10x fewer pixels than
15 full images), and
the parts are composited back to front ("over") in a fixed drawing order.

Pose distributions (per target, per joint local rotation, α = `alpha`):
- pelvis (root) U[-α/3, α/3], chest U[-α/2, α/2], head, forearms, hands, shins, feet U[-α, α];
- **upper arms (shoulders): triangular on [-2α, 2α]** — a wider range, most mass near the bind pose;
- **thighs: uniform on [-α/2, α] with the positive side outward** — legs spread more than they cross;
- the distal joints (forearms, hands, shins, feet) are multiplied by (1 - `coupling`): coupling 1
  makes them rigid with their parents (thigh and shin move as one piece), 0 leaves them independent;
  and by `distal` (1 = the thesis's range; 2 = hands and feet turn twice as far, a training-only
  setting that makes a fused shin + foot cost the L2 twice as much: results/rig_quality.md, round 18);
- the root also translates by U[-shift, shift]·S in x and y.

Every joint pivot lies on the visible boundary between its part and its parent's, so a rig can
read it off a weights map (see `rigging.joints_from_weights`).
"""

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from . import dataset, mocap, skeleton, transforms

PART_NAMES = [
    "pelvis", "chest", "head",
    "l_upper_arm", "l_forearm", "l_hand",
    "r_upper_arm", "r_forearm", "r_hand",
    "l_thigh", "l_shin", "l_foot",
    "r_thigh", "r_shin", "r_foot",
]  # "l" is the image's left
PARENTS = np.array([-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13])
P = len(PART_NAMES)
DISTAL = [4, 5, 7, 8, 10, 11, 13, 14]  # forearms, hands, shins, feet: scaled by (1 - coupling)
DRAW_ORDER = [9, 10, 11, 12, 13, 14, 0, 3, 4, 5, 6, 7, 8, 1, 2]  # back to front: legs, pelvis, arms, chest, head
BOX_PARTS = (0, 1)  # pelvis and chest are rounded boxes, the rest capsules
TEXTURES = ("solid", "stripes", "checker", "dots", "noise")
BACKGROUNDS = ("none", "solid", "noise", "image")
# how a character is painted (the ground truth is the same for every paint): "parts", one colour and texture per part (the
# thesis's Dataset A); "clothed", garments shared by the parts they cover; "patterned", textures that cross the parts and parts
# of two colours; "mono", one colour; "mixed", one of these four per character
PAINTS = ("parts", "clothed", "patterned", "mono", "mixed")
ARMS, LEGS = ((3, 4), (6, 7)), ((9, 10), (12, 13))  # (upper arm, forearm) and (thigh, shin) per side
POSES = ("alpha", "mocap")  # the target poses: Algorithm 1's α ranges, or DeepMimic's motion capture (`mocap`)


@dataclass
class CharacterConfig:
    """Dataset A generator parameters (defaults: the thesis's setting with n = 4)."""

    size: int = 64  # image side S in pixels (32-256 supported, >= 16)
    n: int = 4  # target poses per sample
    alpha: float = 35.0  # pose range α in degrees
    coupling: float = 0.0  # 0 = distal joints independent, 1 = rigid with their parents
    distal: float = 1.0  # the distal joints' range, a multiple of α's (after coupling)
    shift: float = 0.05  # root translation range, fraction of S
    background: str = "none"  # none / solid / noise / image
    paint: str = "parts"  # PAINTS
    poses: str = "alpha"  # POSES: the α-range sampler (Algorithm 1) or motion capture retargeted (`mocap`, needs pybullet)

    def validate(self):
        if self.size < 16:
            raise ValueError(f"size S must be >= 16 pixels, got {self.size}")
        if self.n < 1:
            raise ValueError(f"n (target poses per sample) must be >= 1, got {self.n}")
        if not 0.0 <= self.coupling <= 1.0:
            raise ValueError(f"coupling must be in [0, 1], got {self.coupling}")
        if not 0.0 <= self.distal <= 4.0:
            raise ValueError(f"distal (the distal joints' range, a multiple of alpha's) must be in [0, 4], got {self.distal}")
        if not 0.0 <= self.alpha <= 180.0:
            raise ValueError(f"alpha must be in [0, 180] degrees, got {self.alpha}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got {self.background!r}")
        if self.paint not in PAINTS:
            raise ValueError(f"paint must be one of {PAINTS}, got {self.paint!r}")
        if self.poses not in POSES:
            raise ValueError(f"poses must be one of {POSES}, got {self.poses!r}")
        return self

    def to_dict(self):
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# geometry of the bind pose


def _u(g, N, lo, hi):
    return lo + (hi - lo) * torch.rand(N, generator=g)


def bind_geometry(N: int, S: int, g: torch.Generator) -> dict:
    """Random part sizes for N characters, laid out in the bind T-pose.

    Returns pixel-space tensors: `joints (N, P, 2)` pivots, `a, b (N, P, 2)` each part's axis
    segment, `radius (N, P)` its half width; all parts symmetric left/right."""
    s = _u(g, N, 0.85, 1.08) * S  # overall scale in pixels
    L = lambda base: base * _u(g, N, 0.8, 1.2) * s  # random length
    R = lambda base: base * _u(g, N, 0.75, 1.3) * s  # random half width
    cx = torch.full((N,), (S - 1) / 2)
    hip_y = (S - 1) * 0.57 + 0 * s
    pelvis_w, pelvis_h = R(0.095), R(0.05)
    chest_len, chest_w = L(0.20), R(0.085)
    head_r = R(0.075)
    ua_len, ua_r, fa_len, fa_r, hand_r = L(0.11), R(0.035), L(0.10), R(0.03), R(0.04)
    th_len, th_r, sh_len, sh_r, ft_len, ft_r = L(0.14), R(0.045), L(0.13), R(0.038), L(0.05), R(0.027)
    pelvis_w = torch.maximum(pelvis_w, 1.45 * th_r)  # room for two thighs that do not touch
    waist = torch.stack([cx, hip_y - pelvis_h], -1)
    neck = waist - torch.stack([0 * cx, chest_len], -1)
    zeros = torch.zeros(N, 2)
    joints, a, b, radius = [zeros] * P, [zeros] * P, [zeros] * P, [torch.zeros(N)] * P
    pc = torch.stack([cx, hip_y], -1)
    half_pelvis = torch.stack([pelvis_w, 0 * cx], -1)
    joints[0], a[0], b[0], radius[0] = pc, pc - half_pelvis, pc + half_pelvis, pelvis_h
    joints[1], a[1], b[1], radius[1] = waist, waist, neck, chest_w
    head_c = neck - torch.stack([0 * cx, head_r * 0.9], -1)
    joints[2], a[2], b[2], radius[2] = neck, head_c, head_c, head_r
    for side, (ua, fa, hd, th, sh, ft) in ((-1, (3, 4, 5, 9, 10, 11)), (1, (6, 7, 8, 12, 13, 14))):
        ex = torch.stack([side * torch.ones(N), torch.zeros(N)], -1)  # outward
        ey = torch.tensor([0.0, 1.0]).expand(N, 2)  # down
        # joints sit on the visible boundary between a part and its parent (the shoulder on the
        # chest's side, the hip on the pelvis's lower edge), so they can be read off the label map
        shoulder = neck + ex * chest_w[:, None] + ey * (ua_r * 1.6)[:, None]
        elbow = shoulder + ex * ua_len[:, None]
        wrist = elbow + ex * fa_len[:, None]
        joints[ua], a[ua], b[ua], radius[ua] = shoulder, shoulder, elbow, ua_r
        joints[fa], a[fa], b[fa], radius[fa] = elbow, elbow, wrist, fa_r
        hand_c = wrist + ex * hand_r[:, None] * 0.8
        joints[hd], a[hd], b[hd], radius[hd] = wrist, hand_c, hand_c, hand_r
        hip = pc + ex * torch.maximum(0.9 * pelvis_w - 0.3 * th_r, 1.25 * th_r)[:, None] + ey * pelvis_h[:, None]
        knee = hip + ey * th_len[:, None]
        ankle = knee + ey * sh_len[:, None]
        joints[th], a[th], b[th], radius[th] = hip, hip, knee, th_r
        joints[sh], a[sh], b[sh], radius[sh] = knee, knee, ankle, sh_r
        foot_a = ankle + ey * (ft_r * 0.5)[:, None]
        joints[ft], a[ft], b[ft], radius[ft] = ankle, foot_a, foot_a + ex * ft_len[:, None], ft_r
    return {"joints": torch.stack(joints, 1), "a": torch.stack(a, 1), "b": torch.stack(b, 1), "radius": torch.stack(radius, 1)}


def sample_angles(N: int, n: int, alpha_deg: float, coupling: float, g: torch.Generator, distal: float = 1.0) -> torch.Tensor:
    """Local joint rotations `(N, n, P)` in radians (distributions in the module docstring). The draws
    do not depend on `coupling` or `distal`: they only scale the distal joints' angles."""
    a = math.radians(alpha_deg)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(N, n, generator=g)
    ang = [u(-a, a) for _ in range(P)]
    ang[0], ang[1] = u(-a / 3, a / 3), u(-a / 2, a / 2)
    for j in (3, 6):  # upper arms: triangular on [-2a, 2a]
        ang[j] = (u(-a, a) + u(-a, a))
    for j, out_sign in ((9, 1.0), (12, -1.0)):  # thighs: outward-biased; + turns clockwise on screen
        ang[j] = out_sign * u(-a / 2, a)
    ang = torch.stack(ang, -1)
    scale = torch.ones(P)
    scale[DISTAL] = (1.0 - coupling) * distal
    return ang * scale


# --------------------------------------------------------------------------------------------------
# textures and shapes


def _sample_appearance(N: int, g: torch.Generator, paint: str = "parts", geom: dict | None = None,
                       g_paint: torch.Generator | None = None) -> dict:
    """The paint of N characters (`PAINTS`): per part a colour `colour (N, P, 3)`, a second colour `second` that it turns
    into past the fraction `cut (N, P)` of its length (`_paint_axes`), a texture (`kind`, `freq`, `dir`, `phase`) of
    strength `amp (N, P)`, drawn in the part's own frame (`frame` 0) or the character's bind frame (1: it crosses the
    parts' boundaries), and `outline (N, P)`, the darkening of a part's edge. `geom` (`bind_geometry`) sizes the garments
    (every paint but "parts" needs it, and `g_paint`).
    `g` draws what the parts paint draws, every paint alike, so that the same seed gives the same characters in the same
    poses whatever the paint; the other paints draw the rest from `g_paint`."""
    colour = 0.1 + 0.85 * torch.rand(N, P, 3, generator=g)
    kind = torch.randint(0, len(TEXTURES), (N, P), generator=g)
    freq = (0.12 + 0.2 * torch.rand(N, P, 2, generator=g))  # cycles per pixel at S = 64 (scaled by S)
    ang = math.pi * torch.rand(N, P, 2, generator=g)
    phase = 2 * math.pi * torch.rand(N, P, 2, generator=g)
    app = {"colour": colour, "kind": kind, "freq": freq, "dir": torch.stack([ang.cos(), ang.sin()], -1), "phase": phase,
           "second": colour.clone(), "cut": torch.ones(N, P), "amp": torch.full((N, P), 0.5), "frame": torch.zeros(N, P),
           "outline": torch.zeros(N, P)}
    if paint == "parts":
        return app
    if paint == "mixed":
        pick = torch.randint(0, 4, (N,), generator=g_paint)
        apps = [_repaint(dict(app), p, geom, g_paint) for p in PAINTS[:4]]
        return {k: torch.stack([a[k] for a in apps])[pick, torch.arange(N)] for k in app}
    return _repaint(app, paint, geom, g_paint)


def _repaint(app: dict, paint: str, geom: dict, g: torch.Generator) -> dict:
    """The parts paint `app` of N characters made into `paint` (not "parts"), drawing from `g`."""
    N = app["colour"].shape[0]
    colour = app["colour"]
    every = lambda x: x[:, None].expand(N, P, *x.shape[1:]).clone()  # (N, ...) -> the same for every part (N, P, ...)
    app["frame"] = torch.ones(N, P)
    for k in ("freq", "dir", "phase"):  # one texture over the whole character
        app[k] = every(app[k][:, 0])
    if paint == "mono":
        app["colour"] = app["second"] = every(colour[:, 0])
        app["kind"] = torch.full((N, P), TEXTURES.index("noise"))
        app["freq"] = 0.25 * app["freq"]  # light, smooth shading
        app["amp"] = torch.full((N, P), 0.2)
        return app
    if paint == "patterned":  # the character's texture over every part, each part of two colours, dark outlines
        app["kind"] = every(torch.randint(1, len(TEXTURES), (N,), generator=g))
        app["second"] = 0.1 + 0.85 * torch.rand(N, P, 3, generator=g)
        app["cut"] = 0.5 + 0.5 * torch.rand(N, P, generator=g)  # cuffs, a face, a belt: the far part of a part
        app["amp"] = torch.full((N, P), 0.6)
        app["outline"] = torch.full((N, P), 0.6)
        return app
    # clothed: skin, a shirt over the chest and the arms down to a sleeve's length, trousers over the pelvis and the legs down to
    # theirs, shoes, and sometimes gloves and a hat; a garment's texture crosses the parts it covers
    garment = lambda: 0.1 + 0.85 * torch.rand(N, 3, generator=g)  # (N, 3)
    skin = 0.55 + 0.4 * torch.rand(N, 1, generator=g) * torch.tensor([1.0, 0.8, 0.65])
    shirt, trousers, shoes, gloves, hat = garment(), garment(), garment(), garment(), garment()
    sleeve = torch.rand(N, generator=g)  # 0: no sleeve, 1: down to the wrist (the arm's chain)
    leg = 0.3 + 0.7 * torch.rand(N, generator=g)  # the trousers' length along the leg's chain
    wears = torch.rand(N, 2, generator=g) < 0.3  # gloves, a hat
    shirt_kind = torch.randint(0, len(TEXTURES), (N,), generator=g)
    colour, second, cut = torch.empty(N, P, 3), torch.empty(N, P, 3), torch.ones(N, P)
    colour[:, [0]], colour[:, [1]] = trousers[:, None], shirt[:, None]
    colour[:, 2], second[:, 2] = hat, skin  # the head: a hat's brim, then the face
    cut[:, 2] = torch.where(wears[:, 1], 0.35, 0.0)
    hands, feet = [5, 8], [11, 14]
    colour[:, hands] = torch.where(wears[:, :1, None], gloves[:, None], skin[:, None])
    colour[:, feet] = shoes[:, None]
    length = lambda j: (geom["b"][:, j] - geom["a"][:, j]).norm(dim=-1)  # (N,) part j's axis
    for chain, cover, reach in ((ARMS, shirt, sleeve), (LEGS, trousers, leg)):
        for upper, lower in chain:  # the garment ends at `reach` of the upper part + the lower part
            lu, ll = length(upper), length(lower)
            end = reach * (lu + ll)
            colour[:, upper], colour[:, lower], second[:, upper], second[:, lower] = cover, cover, skin, skin
            cut[:, upper], cut[:, lower] = (end / lu.clamp_min(1e-6)).clamp(0, 1), ((end - lu) / ll.clamp_min(1e-6)).clamp(0, 1)
    for j in (0, 1, *hands, *feet):
        second[:, j] = colour[:, j]
    kinds = torch.full((N, P), TEXTURES.index("noise"))
    kinds[:, [1, 3, 4, 6, 7]] = shirt_kind[:, None]  # the shirt's pattern on the chest and on both arms
    app.update(colour=colour, second=second, cut=cut, kind=kinds, amp=torch.full((N, P), 0.35))
    return app


def _paint_axes(geom: dict, j: int) -> tuple:
    """Where part j's `cut` is measured: an origin `(N, 2)`, a unit direction `(N, 2)` and a length `(N,)` in the bind frame
    (its axis from the proximal end; the head, a disc, from its top down)."""
    a, b, r = geom["a"][:, j], geom["b"][:, j], geom["radius"][:, j]
    if j == 2:
        down = torch.tensor([0.0, 1.0]).expand_as(a)
        return a - r[:, None] * down, down, 2 * r
    L = (b - a).norm(dim=-1)
    return a, (b - a) / L.clamp_min(1e-6)[:, None], L


def _texture(q: torch.Tensor, app: dict, j: int, S: int) -> torch.Tensor:
    """Texture factor in [0, 1] at part-local bind coordinates `q (N, V, K², 2)` -> `(N, V, K²)`.

    Two sinusoids s1, s2 along random directions make every kind: solid (0), stripes (s1),
    checker (s1·s2), dots (where both peak), noise (their incommensurate sum); a per-part coefficient
    vector picks the kind, which keeps this a handful of batched operations."""
    f = app["freq"][:, j] * (64.0 / S)  # (N, 2) cycles per pixel
    proj = torch.einsum("nvkc,nmc->nvkm", q, app["dir"][:, j])  # (N, V, K², 2) along the two directions
    s = torch.sin(2 * math.pi * f[:, None, None] * proj + app["phase"][:, j][:, None, None])
    s1, s2 = s[..., 0], s[..., 1]
    c = _TEXTURE_COEF[app["kind"][:, j]][:, None, None]  # (N, 1, 1, 5)
    dots = (s1 + s2 - 1.0).clamp_min(0)
    return c[..., 0] + c[..., 1] * s1 + c[..., 2] * (s1 * s2) + c[..., 3] * dots + c[..., 4] * s2


# rows: solid, stripes, checker, dots, noise; columns: constant, s1, s1*s2, dots, s2 (t stays in [0, 1])
_TEXTURE_COEF = torch.tensor([
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [0.5, 0.5, 0.0, 0.0, 0.0],
    [0.5, 0.0, 0.5, 0.0, 0.0],
    [0.0, 0.0, 0.0, 1.0, 0.0],
    [0.5, 0.25, 0.0, 0.0, 0.25],
])


def _sdf(q: torch.Tensor, a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, box: bool) -> torch.Tensor:
    """Signed distance (pixels) of part-local points `q (N, V, K², 2)` to the capsule, or rounded box,
    around segment a-b `(N, 2)` with half width `r (N,)`."""
    a, b, r = a[:, None, None], b[:, None, None], r[:, None, None]
    ab = b - a
    L2 = (ab * ab).sum(-1).clamp_min(1e-9)
    if not box:
        h = (((q - a) * ab).sum(-1) / L2).clamp(0, 1)
        return (q - a - h[..., None] * ab).norm(dim=-1) - r
    L = L2.sqrt()
    e = ab / L[..., None]
    rel = q - (a + b) / 2
    u = (rel * e).sum(-1).abs() - L / 2
    v = (rel[..., 0] * -e[..., 1] + rel[..., 1] * e[..., 0]).abs() - r
    rc = 0.45 * r  # corner radius
    du, dv = u + rc, v + rc
    outside = torch.sqrt(du.clamp_min(0) ** 2 + dv.clamp_min(0) ** 2)
    return outside + torch.minimum(torch.maximum(du, dv), torch.zeros_like(du)) - rc


def _background(kind: str, N: int, S: int, g: torch.Generator, image=None) -> torch.Tensor:
    """`(N, 3, S, S)` background colours."""
    if kind == "solid":
        return (0.1 + 0.8 * torch.rand(N, 3, 1, 1, generator=g)).expand(N, 3, S, S)
    if kind == "noise":
        low = torch.rand(N, 3, 6, 6, generator=g)
        return torch.nn.functional.interpolate(low, size=(S, S), mode="bicubic", align_corners=False).clamp(0, 1)
    if kind == "image":
        if image is None:
            raise ValueError("background='image' needs background_image (an (H, W, 3) array)")
        img = torch.as_tensor(np.asarray(image), dtype=torch.float32)
        if img.ndim != 3 or img.shape[-1] < 3:
            raise ValueError(f"background_image must be (H, W, 3), got {tuple(img.shape)}")
        img = img[..., :3].permute(2, 0, 1)[None] / (255.0 if img.max() > 1.5 else 1.0)
        img = torch.nn.functional.interpolate(img, size=(S, S), mode="bilinear", antialias=True, align_corners=False)
        return img.expand(N, 3, S, S)
    raise ValueError(f"background must be one of {BACKGROUNDS}, got {kind!r}")


# --------------------------------------------------------------------------------------------------
# rendering


def render_views(geom: dict, app: dict, world: torch.Tensor, S: int) -> tuple:
    """Render N characters in V views. `world (N, V, P, 2, 3)` bind -> view transforms (pixels).

    Returns `(images (N, V, 4, S, S) premultiplied, labels (N, V, S, S) int64, -1 background)`."""
    N, V = world.shape[:2]
    inv = transforms.invert(world)  # (N, V, P, 2, 3) view pixels -> bind pixels
    canvas = torch.zeros(N * V * S * S + 1, 4)  # last row: a sink for window pixels off the image
    labels = torch.full((N * V * S * S + 1,), -1, dtype=torch.int8)
    img_base = (torch.arange(N * V) * (S * S)).view(N, V, 1)
    for j in DRAW_ORDER:
        a, b, r = geom["a"][:, j], geom["b"][:, j], geom["radius"][:, j]  # (N, 2), (N, 2), (N,)
        L = (b - a).norm(dim=-1)
        reach = torch.hypot(L / 2, r) if j in BOX_PARTS else L / 2 + r  # (N,) from the centre
        K = int(math.ceil(2 * float(reach.max()) + 2))  # + the anti-aliasing pixel on both sides
        centre = transforms.apply(world[:, :, j], ((a + b) / 2)[:, None, None, :]).squeeze(-2)  # (N, V, 2)
        origin = torch.round(centre - (K - 1) / 2)
        k = torch.arange(K, dtype=torch.float32)
        wy, wx = torch.meshgrid(k, k, indexing="ij")
        pix = origin[:, :, None, :] + torch.stack([wx, wy], -1).reshape(1, 1, K * K, 2)  # (N, V, K², 2)
        q = transforms.apply(inv[:, :, j], pix)  # (N, V, K², 2) bind-pose coordinates of the window
        sdf = _sdf(q, a, b, r, j in BOX_PARTS)  # (N, V, K²)
        cov = (0.5 - sdf).clamp(0, 1)  # anti-aliased coverage
        frame = app["frame"][:, j][:, None, None, None]  # (N, 1, 1, 1): 1 = the texture is fixed in the character's frame
        t = _texture(q - (1 - frame) * a[:, None, None], app, j, S)
        o, e, L = _paint_axes(geom, j)
        along = torch.einsum("nvkc,nc->nvk", q - o[:, None, None], e)  # (N, V, K²) pixels past the origin, along the part
        first = (app["cut"][:, j] * L)[:, None, None] - along + 0.5  # > 0: the first colour (anti-aliased over a pixel)
        w = first.clamp(0, 1)[..., None]  # (N, V, K², 1)
        second = app["second"][:, j][:, None, None, :]
        base = second + w * (app["colour"][:, j][:, None, None, :] - second)  # (exactly `colour` where the two are one)
        edge = 1 - app["outline"][:, j][:, None, None] * (sdf > -1.5).float()  # a dark outline along the part's edge
        col = base * (1 - app["amp"][:, j][:, None, None, None] * t[..., None]) * edge[..., None]  # (N, V, K², 3)
        xi, yi = pix[..., 0].long(), pix[..., 1].long()
        inside = (xi >= 0) & (xi < S) & (yi >= 0) & (yi < S) & (cov > 0)
        idx = torch.where(inside, img_base + yi.clamp(0, S - 1) * S + xi.clamp(0, S - 1), N * V * S * S).reshape(-1)
        c = cov.reshape(-1, 1)
        old = canvas[idx]  # (N*V*K², 4)
        old.mul_(1 - c)  # premultiplied "over"
        old[:, :3] += col.reshape(-1, 3) * c
        old[:, 3:] += c
        canvas[idx] = old
        labels[idx] = torch.where(c[:, 0] > 0.5, torch.tensor(j, dtype=torch.int8), labels[idx])
    images = canvas[:-1].view(N, V, S, S, 4).permute(0, 1, 4, 2, 3).contiguous()
    return images, labels[:-1].view(N, V, S, S).long()


def generate(
    N: int, config: CharacterConfig | None = None, seed: int = 0, background_image=None, chunk: int = 256, progress: bool = False,
    return_state: bool = False, same_character: bool = False,
) -> dict:
    """N Dataset A samples (Algorithm 1), deterministic from `(seed, chunk)`.

    Returns a dict of tensors (premultiplied float images):
      bind (N, 4, S, S), targets (N, n, 4, S, S), parts (N, S, S) int64 (-1 background),
      target_parts (N, n, S, S), target_transforms (N, n, P, 2, 3) bind -> target pixel maps,
      joints (N, P, 2) bind pivots, parents (P,), part_names (list of P);
    with `return_state`, also `state`: the geometry and appearance, to render new poses of the same
    characters with `render_views(state["geom"], state["app"], world, S)`.
    `same_character`: one character (drawn once from the seed) in N different pose sets — the
    per-character regime of the thesis's Dataset B."""
    cfg = (config or CharacterConfig()).validate()
    if N < 1:
        raise ValueError(f"N (samples) must be >= 1, got {N}")
    S, n = cfg.size, cfg.n
    g = torch.Generator().manual_seed(int(seed))
    out = {k: [] for k in ("bind", "targets", "parts", "target_parts", "target_transforms", "joints")}
    geoms, apps = [], []
    from tqdm.auto import tqdm

    bar = tqdm(total=N, desc="Dataset A", unit="sample", disable=not progress)
    g_paint = torch.Generator().manual_seed(int(seed) + 1_000_003)  # the paints' own draws (`_sample_appearance`)
    g_pose = torch.Generator().manual_seed(int(seed) + 2_000_003)  # the motion capture's
    if same_character:
        geom1 = bind_geometry(1, S, g)
        app1 = _sample_appearance(1, g, cfg.paint, geom1, g_paint)
    for start in range(0, N, chunk):
        Nc = min(chunk, N - start)
        if same_character:
            geom = {k: v.expand(Nc, *v.shape[1:]).clone() for k, v in geom1.items()}
            app = {k: v.expand(Nc, *v.shape[1:]).clone() for k, v in app1.items()}
        else:
            geom = bind_geometry(Nc, S, g)
            app = _sample_appearance(Nc, g, cfg.paint, geom, g_paint)
        angles = sample_angles(Nc, n, cfg.alpha, cfg.coupling, g, cfg.distal)  # (Nc, n, P)
        if cfg.poses == "mocap":  # real motion instead, drawn on a generator of its own (the characters stay the same)
            world = mocap.sampler().sample(Nc, n, g_pose)  # (Nc, n, P) world 2D angles
            angles = world - torch.cat([torch.zeros_like(world[..., :1]), world[..., PARENTS[1:]]], -1)
        shift = (2 * torch.rand(Nc, n, 2, generator=g) - 1) * cfg.shift * S
        T = skeleton.forward_kinematics(angles, geom["joints"][:, None], PARENTS, root_translation=shift)
        world = torch.cat([transforms.identity(Nc, 1, P), T], 1)  # (Nc, V, P, 2, 3), view 0 = bind
        images, labels = render_views(geom, app, world, S)
        if cfg.background != "none":
            bg = _background(cfg.background, Nc, S, g, background_image)  # (Nc, 3, S, S)
            a = images[:, :, 3:4]
            images = torch.cat([images[:, :, :3] + (1 - a) * bg[:, None], torch.ones_like(a)], 2)
        out["bind"].append(images[:, 0])
        out["targets"].append(images[:, 1:])
        out["parts"].append(labels[:, 0])
        out["target_parts"].append(labels[:, 1:])
        out["target_transforms"].append(T)
        out["joints"].append(geom["joints"])
        geoms.append(geom)
        apps.append(app)
        bar.update(Nc)
    bar.close()
    res = {k: torch.cat(v) for k, v in out.items()}
    res["parents"] = torch.as_tensor(PARENTS)
    res["part_names"] = list(PART_NAMES)
    if return_state:
        res["state"] = {"geom": {k: torch.cat([g[k] for g in geoms]) for k in geoms[0]},
                        "app": {k: torch.cat([a[k] for a in apps]) for k in apps[0]}}
    return res


def idealised_weights(parts: torch.Tensor, num_parts: int = P, background: str = "nearest") -> torch.Tensor:
    """The idealised weights of thesis Fig. 4-9: one-hot of a part-label map.

    parts `(B, H, W)` int (-1 background) -> `(B, P, H, W)` float. Background pixels get the weight of
    the nearest part ("nearest", a partition of unity everywhere, so the whole canvas moves as in
    exact LBS) or all zeros ("zero")."""
    if parts.ndim != 3:
        raise ValueError(f"parts must be (B, H, W), got {tuple(parts.shape)}")
    if background not in ("nearest", "zero"):
        raise ValueError(f"background must be 'nearest' or 'zero', got {background!r}")
    inside = parts >= 0
    onehot = torch.nn.functional.one_hot(parts.clamp_min(0).long(), num_parts).permute(0, 3, 1, 2).float() * inside[:, None]
    if background == "zero":
        return onehot
    from . import rigging

    return rigging.extend_weights(onehot, inside.float())  # each background pixel: its nearest part's


def skeleton_of(sample: dict, i: int = 0) -> skeleton.Skeleton:
    """The ground-truth `Skeleton` of sample i of a `generate` result (or a loaded dataset)."""
    return skeleton.Skeleton(parents=np.asarray(sample["parents"]), joints=np.asarray(sample["joints"][i]),
                             names=list(sample["part_names"]))


def make_dataset_a(out, samples: int, config: CharacterConfig | None = None, seed: int = 0, force: bool = False,
                   quiet: bool = False, background_image=None, same_character: bool = False):
    """Write a Dataset A file (schema of `dataset`) atomically; returns its path.

    Idempotent: an existing file made with the same parameters is kept (and said so); one made with
    other parameters is an error unless `force`."""
    from pathlib import Path

    from . import __version__

    cfg = (config or CharacterConfig()).validate()
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    out = Path(out)
    meta = {"generator": "dataset_a", "params": {**cfg.to_dict(), "same_character": same_character}, "seed": int(seed),
            "samples": int(samples), "deeprig_lite": __version__}
    if out.exists() and not force:
        try:
            old = dataset.load(out)["meta"]
        except ValueError:
            old = None
        if old is not None:  # files made before a generator parameter existed made its default
            old = {**old, "params": {**CharacterConfig().to_dict(), **old.get("params", {})}}
        same = old is not None and all(old.get(k) == meta[k] for k in ("generator", "params", "seed", "samples"))
        if same:
            if not quiet:
                print(f"{out} exists with the same parameters: kept (force to rebuild)")
            return out
        raise ValueError(f"{out} exists with different parameters or is not a dataset file; use --force to overwrite it")
    res = generate(samples, cfg, seed=seed, background_image=background_image, progress=not quiet, same_character=same_character)
    dataset.save(out, dataset.arrays_from_samples(res), meta)
    if not quiet:
        print(f"wrote {out}: {samples} samples, S={cfg.size}, n={cfg.n} ({out.stat().st_size / 2**20:.1f} MiB)")
    return out


class StreamingDatasetA(torch.utils.data.IterableDataset):
    """An endless stream of fresh Dataset A batches (a new character every sample).

    Batch k of stream `seed` is a pure function of `(seed, rank, k)` — `batch(k)` returns it
    directly — so a resumed run sees exactly the batches it would have seen, and DataLoader worker
    w of W yields batches w, w + W, w + 2W, … (the DataLoader interleaves them back in order).
    Use with `DataLoader(stream, batch_size=None, num_workers=W)`."""

    def __init__(self, batch_size: int = 8, config=None, seed: int = 0, rank: int = 0, start: int = 0):
        self.batch_size, self.seed, self.rank, self.start = batch_size, seed, rank, start
        self.config = (config or CharacterConfig()).validate()

    def batch_seed(self, k: int) -> int:
        return int(np.random.SeedSequence([self.seed, self.rank, k]).generate_state(1)[0])

    def batch(self, k: int) -> dict:
        return generate(self.batch_size, self.config, seed=self.batch_seed(k))

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        k = self.start + wid
        while True:
            yield self.batch(k)
            k += nw
