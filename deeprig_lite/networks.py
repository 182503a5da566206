"""Network A (attachment weights, §3.3.1-3.3.2, Fig. 3-7/3-8) and Network B (transforms, §3.3.3,
Fig. 3-9/3-10).

Network A: bind image `(B, C, S, S)` -> attachment weights `(B, m, S, S)` (and optionally a mask
`(B, 1, S, S)`). Convolutions and max-pooling, then a decoder that works at the weights-texture
size w₂ = `fraction`·S (the thesis's best was 0.75), whose logits are bilinearly resized to S.
Partition of unity comes from a **softmax over the m channels**; the thesis says a sigmoid enforces
it, which it does not — `activation="sigmoid"` keeps that variant so the notebook can measure it.
With `segments` > 0 (our addition) the logits are averaged over superpixels of the bind image before
the softmax (`bind_segments`, `segment_mean`), so a whole superpixel goes to one channel: weights free
per pixel learn to hedge Network B's sub-pixel errors (results/rig_quality.md).

Network B: the whole input stack `(B, n+1, C, S, S)` -> θ, Δx, Δy for every (target, joint) ->
inverse transforms `tinv (B, n, m, 2, 3)` in the renderer's convention (pixel space, see
`transforms`). θ, Δx, Δy act in normalised coordinates: a rotation about the image centre and a
shift in units of half the image, `T⁻¹_norm = [R(θ) | Δ]` (what `affine_grid` takes), converted
to pixels once. `transform="affine"` predicts the 2x3 matrices directly (§3.4.1: allows scale and
skew for elastic characters). Initialisation (`init`) is a documented choice: "random" (the thesis:
the transforms start random, which §3.4.2's locking relies on) or "identity".
"""

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import procedure, transforms


def coord_channels(B: int, H: int, W: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """`(B, 2, H, W)` normalised x and y coordinates in [-1, 1] (CoordConv inputs)."""
    ys = torch.linspace(-1, 1, H, device=device, dtype=dtype)
    xs = torch.linspace(-1, 1, W, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy]).expand(B, 2, H, W)


def joint_hints(joints: torch.Tensor, S: int, sigma: float = 2.0, per_joint: bool = False) -> torch.Tensor:
    """Joint-hint input channels (thesis §5.2, Fig. 5-4): Gaussian blobs at user-placed joints.

    joints `(B, k, 2)` pixel (x, y) -> `(B, k, S, S)` one blob per channel (`per_joint`) or
    `(B, 1, S, S)` all blobs in one channel (max over joints)."""
    if joints.ndim != 3 or joints.shape[-1] != 2:
        raise ValueError(f"joints must be (B, k, 2) pixel positions, got {tuple(joints.shape)}")
    grid = transforms.pixel_grid(S, S, dtype=joints.dtype, device=joints.device)  # (S, S, 2)
    d2 = (grid[None, None] - joints[:, :, None, None, :]).square().sum(-1)  # (B, k, S, S)
    blobs = torch.exp(-d2 / (2 * sigma**2))
    return blobs if per_joint else blobs.amax(1, keepdim=True)


def _conv(cin, cout, k=3, norm: bool = False):
    layers = [nn.Conv2d(cin, cout, k, padding=k // 2)]
    if norm:
        layers.append(nn.GroupNorm(min(8, cout), cout))
    layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


@dataclass
class NetworkAConfig:
    """Network A hyper-parameters."""

    m: int = 15  # weight channels (joints)
    in_channels: int = 4  # RGBA bind image
    hints: int = 0  # extra joint-hint input channels (§5.2)
    fraction: float = 0.75  # weights-texture size w2 = fraction * S (§3.4.1)
    activation: str = "softmax"  # "softmax" (partition of unity) or "sigmoid" (the thesis's text)
    mask: bool = False  # extra sigmoid mask head (§3.3.2)
    width: int = 16  # channels of the first layer (doubles with each pooling, capped at 4x)
    coords: bool = True  # append x, y coordinate channels to the input (CoordConv)
    norm: bool = False  # GroupNorm after every convolution
    segments: float = 0.0  # > 0: the weights' logits are averaged over superpixels of the bind image (Felzenszwalb's scale; 0 = off)


_SEGMENT_CACHE = 2  # bind-image batches whose superpixels NetworkA keeps


def bind_segments(bind: torch.Tensor, scale: float = 5.0) -> torch.Tensor:
    """Superpixels of each bind image: `(B, C, S, S)` -> `(B, S, S)` int64 segment ids, numbered on
    from one image to the next (so the batch's ids are distinct), by Felzenszwalb & Huttenlocher's
    graph segmentation (`skimage.segmentation.felzenszwalb` of the premultiplied colour; sigma 0.5,
    segments of at least 4 pixels at 64², scaled with the area). A character's parts differ in colour
    (Dataset A) or at least meet at edges, so a superpixel rarely straddles two parts (on three 64²
    Dataset A characters the best labelling of their 69–126 superpixels scores part mIoU 0.90–0.97)."""
    from skimage.segmentation import felzenszwalb

    B, _, H, W = bind.shape
    min_size = max(1, round(4 * H * W / 64**2))
    rgb = bind[:, :3].detach().permute(0, 2, 3, 1).cpu().double().numpy()  # (B, S, S, 3)
    out, offset = [], 0
    for img in rgb:  # one library call per image
        seg = torch.from_numpy(felzenszwalb(img, scale=scale, sigma=0.5, min_size=min_size)).long()
        out.append(seg + offset)
        offset += int(seg.max()) + 1
    return torch.stack(out).to(bind.device)  # (B, S, S)


def pooling_gate(bind: torch.Tensor, pooled: torch.Tensor, own: torch.Tensor, gate: float) -> torch.Tensor:
    """Per character, the pooled weights `pooled (B, m, S, S)` where the superpixels agree with Network A's own per-pixel
    weights `own (B, m, S, S)`, else `own` (logits work alike): the superpixels apply where colour bounds the parts, and the
    image shows whether it does through the network itself. Where pooling changes the largest channel of more than `gate`
    of the character's pixels (alpha > 0.5 of `bind (B, C, S, S)`; every pixel of an opaque RGB image), its superpixels cut
    across what the network found: a garment over several parts, a character of one colour. Compared after the band's
    re-cut of each (round 29: on held-out characters pooling then changes 1-8 % of a parts-painted character's labels, 8-16 %
    of a clothed one's, 17-31 % of a one-colour one's; before it, 8-13 % of a parts-painted one's)."""
    inside = procedure.bind_foreground(bind[:, None])[:, 0] > 0.5  # (B, S, S)
    changed = ((pooled.argmax(1) != own.argmax(1)) & inside).sum((1, 2)) / inside.sum((1, 2)).clamp_min(1)  # (B,)
    return torch.where((changed > gate)[:, None, None, None], own, pooled)


def segment_mean(z: torch.Tensor, segments: torch.Tensor) -> torch.Tensor:
    """Average `z (B, k, S, S)` over each segment of `segments (B, S, S)` (distinct ids across the batch):
    every pixel gets its segment's mean; the gradient spreads evenly over the segment."""
    B, k, H, W = z.shape
    ids = segments.reshape(-1)  # (B*S*S,)
    flat = z.permute(0, 2, 3, 1).reshape(-1, k)  # (B*S*S, k)
    total = torch.zeros(int(ids.max()) + 1, k, dtype=z.dtype, device=z.device).index_add_(0, ids, flat)
    count = torch.bincount(ids, minlength=total.shape[0]).clamp_min(1).to(z.dtype)
    return (total / count[:, None])[ids].view(B, H, W, k).permute(0, 3, 1, 2)  # (B, k, S, S)


class NetworkA(nn.Module):
    """Bind image -> attachment weights (and mask). See the module docstring."""

    POOLS = 3  # max-pooling layers: the smallest feature map is S / 8

    def __init__(self, config: NetworkAConfig | None = None, **kw):
        super().__init__()
        cfg = config or NetworkAConfig(**kw)
        if cfg.m < 1:
            raise ValueError(f"m (weight channels) must be >= 1, got {cfg.m}")
        if not 0 < cfg.fraction <= 1:
            raise ValueError(f"fraction (weights-texture size / input size) must be in (0, 1], got {cfg.fraction}")
        if not (cfg.segments >= 0 and math.isfinite(cfg.segments)):
            raise ValueError(f"segments (a superpixel scale) must be >= 0, got {cfg.segments}")
        if cfg.activation not in ("softmax", "sigmoid"):
            raise ValueError(f"activation must be 'softmax' or 'sigmoid', got {cfg.activation!r}")
        self.config = cfg
        c1, c2, c3 = cfg.width, 2 * cfg.width, 4 * cfg.width
        cin = cfg.in_channels + cfg.hints + (2 if cfg.coords else 0)
        self.e1 = _conv(cin, c1, norm=cfg.norm)  # S
        self.e2 = _conv(c1, c2, norm=cfg.norm)  # S/2
        self.e3 = _conv(c2, c3, norm=cfg.norm)  # S/4
        self.e4 = _conv(c3, c3, norm=cfg.norm)  # S/8
        self.d3 = _conv(2 * c3, c2, norm=cfg.norm)  # S/4
        self.d2 = _conv(2 * c2, c1, norm=cfg.norm)  # S/2
        self.head = nn.Sequential(nn.Conv2d(2 * c1 + (2 if cfg.coords else 0), c2, 1), nn.ReLU(inplace=True))  # at w2
        self.weights_out = nn.Conv2d(c2, cfg.m, 1)
        self.mask_out = nn.Conv2d(c2, 1, 1) if cfg.mask else None  # the mask head (§3.3.2), its own sigmoid
        # the superpixels of the last bind images found or given, the latest first: (bind, scale, segments); two entries, so that a
        # fixed test set and the batch that training passes keep theirs (one character's file: computed once)
        self._segments_cache = []

    @property
    def min_size(self) -> int:
        """Smallest input side: the deepest feature map must keep at least 2x2 pixels."""
        return 2 ** (self.POOLS + 1)

    def logits(self, bind: torch.Tensor, hints: torch.Tensor | None = None) -> torch.Tensor:
        """Pre-activation logits `(B, m [+1 mask], S, S)` (bilinearly resized from w2)."""
        return self.output_logits(self.features(bind, hints), bind.shape[-2:])

    def features(self, bind: torch.Tensor, hints: torch.Tensor | None = None) -> torch.Tensor:
        """What the output layers read: `(B, c2, h2, w2)` at the weights texture's size."""
        cfg = self.config
        if bind.ndim != 4 or bind.shape[1] != cfg.in_channels:
            raise ValueError(f"bind must be (B, {cfg.in_channels}, S, S), got {tuple(bind.shape)}")
        B, _, H, W = bind.shape
        if min(H, W) < self.min_size:
            raise ValueError(f"image {H}x{W} is smaller than Network A's receptive field needs ({self.min_size}x{self.min_size})")
        x = bind
        if cfg.hints:
            if hints is None or hints.shape != (B, cfg.hints, H, W):
                got = None if hints is None else tuple(hints.shape)
                raise ValueError(f"this Network A takes {cfg.hints} joint-hint channels (B, {cfg.hints}, {H}, {W}), got {got}")
            x = torch.cat([x, hints], 1)
        if cfg.coords:
            x = torch.cat([x, coord_channels(B, H, W, x.device, x.dtype)], 1)
        e1 = self.e1(x)  # (B, c1, S, S)
        e2 = self.e2(F.max_pool2d(e1, 2))  # (B, c2, S/2, S/2)
        e3 = self.e3(F.max_pool2d(e2, 2))  # (B, c3, S/4, S/4)
        e4 = self.e4(F.max_pool2d(e3, 2))  # (B, c3, S/8, S/8)
        d3 = self.d3(torch.cat([F.interpolate(e4, size=e3.shape[-2:], mode="bilinear", align_corners=False), e3], 1))
        d2 = self.d2(torch.cat([F.interpolate(d3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2], 1))
        h2, w2 = max(1, round(cfg.fraction * H)), max(1, round(cfg.fraction * W))  # the weights texture
        feats = [F.interpolate(d2, size=(h2, w2), mode="bilinear", align_corners=False),
                 F.interpolate(e1, size=(h2, w2), mode="bilinear", align_corners=False, antialias=cfg.fraction < 1)]
        if cfg.coords:
            feats.append(coord_channels(B, h2, w2, x.device, x.dtype))
        return self.head(torch.cat(feats, 1))  # (B, c2, h2, w2)

    def output_logits(self, h: torch.Tensor, size) -> torch.Tensor:
        """`features` -> logits `(B, m [+1 mask], *size)`."""
        z = self.weights_out(h) if self.mask_out is None else torch.cat([self.weights_out(h), self.mask_out(h)], 1)
        return F.interpolate(z, size=tuple(size), mode="bilinear", align_corners=False)  # (B, m [+1], S, S)

    def row_inputs(self, h: torch.Tensor, bind: torch.Tensor) -> torch.Tensor:
        """What each row of the output layer reads at each pixel: `features` `h (B, c2, h2, w2)` resized to the bind image's size
        and averaged over its superpixels where this network pools -> `(B, c2, S, S)`. Both steps are linear and keep constants,
        so `weights_out` (a 1x1 convolution) applied to this gives `weight_logits(output_logits(h)[:, :m], bind)`;
        `reseeding.teach_split` trains rows of the output layer on it."""
        x = F.interpolate(h, size=tuple(bind.shape[-2:]), mode="bilinear", align_corners=False)  # (B, c2, S, S)
        if self.config.segments > 0:
            x = segment_mean(x, self.segments(bind))
        return x

    def forward(self, bind: torch.Tensor, hints: torch.Tensor | None = None):
        """`bind (B, C, S, S)` -> `weights (B, m, S, S)`, or `(weights, mask (B, 1, S, S))` with a mask head."""
        z = self.logits(bind, hints)
        m = self.config.m
        weights = self._activate(self.weight_logits(z[:, :m], bind))
        if self.config.mask:
            return weights, torch.sigmoid(z[:, m:])
        return weights

    def _activate(self, wz: torch.Tensor) -> torch.Tensor:
        """The weight logits `(B, m, S, S)` -> weights: softmax (a partition of unity) or the thesis's sigmoid."""
        return torch.softmax(wz, 1) if self.config.activation == "softmax" else torch.sigmoid(wz)

    def pooled_and_own(self, bind: torch.Tensor) -> tuple:
        """One pass of a pooling network: `(pooled, own, mask)`, its weights `(B, m, S, S)` with the logits averaged over the
        superpixels (what `forward` gives) and without (per pixel), and the mask `(B, 1, S, S)` (None without a mask head).
        `model.RigModel.attachment_weights` chooses between them per character (`pooling_gate`)."""
        z = self.logits(bind)
        m = self.config.m
        mask = torch.sigmoid(z[:, m:]) if self.config.mask else None
        return self._activate(self.weight_logits(z[:, :m], bind)), self._activate(z[:, :m]), mask

    def weight_logits(self, z: torch.Tensor, bind: torch.Tensor) -> torch.Tensor:
        """What the softmax reads: the m weight logits `z (B, m, S, S)` averaged over the bind image's
        superpixels where this network pools."""
        if self.config.segments > 0:
            z = segment_mean(z, self.segments(bind))  # (B, m, S, S) one value per superpixel
        return z

    def segments(self, bind: torch.Tensor) -> torch.Tensor:
        """`bind_segments` of the bind images, reused while the same images come again."""
        kept = self._kept_segments(bind)
        if kept is not None:
            return kept[2]
        seg = bind_segments(bind, self.config.segments)
        self.use_segments(bind, seg)
        return seg

    def use_segments(self, bind: torch.Tensor, segments: torch.Tensor) -> None:
        """Take `bind_segments(bind, config.segments)` computed elsewhere (training makes the next batch's
        on a thread): the next pass over these bind images reuses them."""
        old = self._kept_segments(bind)
        rest = [e for e in self._segments_cache if e is not old]
        self._segments_cache = [(bind.detach().clone(), self.config.segments, segments.to(bind.device)), *rest][:_SEGMENT_CACHE]

    def _kept_segments(self, bind: torch.Tensor):
        """The kept `(bind, scale, segments)` of these bind images at this scale, or None."""
        for entry in self._segments_cache:
            last, scale, _ = entry
            if scale == self.config.segments and last.shape == bind.shape and last.device == bind.device and torch.equal(last, bind):
                return entry
        return None

    def mask_parameters(self):
        """Parameters that only feed the mask output (locked by staggered training, §3.4.2)."""
        return list(self.mask_out.parameters()) if self.mask_out is not None else []


@dataclass
class NetworkBConfig:
    """Network B hyper-parameters."""

    m: int = 15  # joints
    n: int = 4  # target poses
    in_channels: int = 4  # channels per image of the stack
    transform: str = "rigid"  # "rigid" (θ, Δx, Δy) or "affine" (2x3 directly, §3.4.1)
    init: str = "random"  # "random" (the thesis) or "identity"
    init_angle: float = 0.5  # random init: θ ~ U[-init_angle, init_angle] radians
    init_shift: float = 0.1  # random init: Δ ~ U[-init_shift, init_shift] (normalised units)
    width: int = 32  # channels of the first layer
    coords: bool = True  # coordinate channels on the input
    norm: bool = False  # GroupNorm after every convolution
    design: str = "regress"  # "regress" (the thesis: the whole stack -> numbers) or "keypoints" (see KeypointNetworkB)
    temperature: float = 0.1  # keypoints: softmax temperature of the heatmaps
    read_size: int = 0  # keypoints: read larger images average-pooled to this side (0 = as they are; keypoints stay normalised)


def _check_stack(stack: torch.Tensor, cfg: "NetworkBConfig") -> tuple:
    """Network B's input check; returns the stack's shape `(B, n+1, C, H, W)`."""
    if stack.ndim != 5 or stack.shape[1] != cfg.n + 1 or stack.shape[2] != cfg.in_channels:
        raise ValueError(f"stack must be (B, n+1={cfg.n + 1}, C={cfg.in_channels}, S, S), got {tuple(stack.shape)}")
    B, V, C, H, W = stack.shape
    if min(H, W) < 16:
        raise ValueError(f"image {H}x{W} is smaller than Network B's receptive field needs (16x16)")
    return B, V, C, H, W


class KeypointNetworkB(nn.Module):
    """Network B, keypoint design (our variant, after FOMM/MRAA): one shared network reads each image
    of the stack on its own and finds, per joint, a keypoint (soft-argmax of a heatmap) and an
    orientation (heatmap-pooled cos/sin). The transform of joint j into target t is the rigid map
    that takes the target's keypoint and orientation to the bind image's:
    T⁻¹_norm(x) = R(φ_bind − φ_t) (x − p_t) + p_bind. Same inputs and outputs as `NetworkB`;
    the joints' identities are shared across images, which the regressing design must learn.
    With `read_size` larger images are average-pooled to that side first: the keypoints are in
    normalised units, so nothing downstream changes (at 64² read at 32²: a quarter of the arithmetic,
    no loss of part quality measured, results/rig_quality.md round 5)."""

    def __init__(self, cfg: "NetworkBConfig", seed: int | None = None):
        super().__init__()
        self.config = cfg
        if cfg.transform != "rigid":
            raise ValueError("the keypoint design of Network B predicts rigid transforms only")
        if cfg.read_size and cfg.read_size < 16:
            raise ValueError(f"read_size {cfg.read_size} is smaller than Network B's receptive field needs (16)")
        w = max(4, cfg.width // 2)  # it runs on every image of the stack: kept light
        cin = cfg.in_channels + (2 if cfg.coords else 0)
        self.e1, self.e2, self.e3 = _conv(cin, w, norm=cfg.norm), _conv(w, 2 * w, norm=cfg.norm), _conv(2 * w, 2 * w, norm=cfg.norm)
        self.d = _conv(4 * w, 2 * w, k=1, norm=cfg.norm)
        self.out = nn.Conv2d(2 * w, 3 * cfg.m, 1)  # heatmap logit, cos, sin per joint, at S/2
        g = torch.Generator().manual_seed(seed if seed is not None else 0)
        # distinct starting places for the joints' keypoints (a weak prior, learnable away)
        self.register_buffer("prior_centres", 1.2 * torch.rand(cfg.m, 2, generator=g) - 0.6)
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()
            ang = 2 * math.pi * torch.rand(cfg.m, generator=g)
            self.out.bias[cfg.m:2 * cfg.m] = ang.cos()
            self.out.bias[2 * cfg.m:] = ang.sin()

    def keypoints(self, images: torch.Tensor):
        """images `(N, C, S, S)` -> keypoints `(N, m, 2)` normalised (x, y), angles `(N, m)`, heatmaps."""
        r = self.config.read_size
        if r and max(images.shape[-2:]) > r:
            images = F.adaptive_avg_pool2d(images, r)
        N, C, H, W = images.shape
        x = images
        if self.config.coords:
            x = torch.cat([x, coord_channels(N, H, W, x.device, x.dtype)], 1)
        e1 = self.e1(x)  # (N, w, S, S)
        e2 = self.e2(F.max_pool2d(e1, 2))  # (N, 2w, S/2)
        e3 = self.e3(F.max_pool2d(e2, 2))  # (N, 2w, S/4)
        d = self.d(torch.cat([F.interpolate(e3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2], 1))
        z = self.out(d)  # (N, 3m, S/2, S/2)
        m = self.config.m
        h, w = z.shape[-2:]
        # keypoints are read on a [-1, 1] grid of the heatmap's cells, wider by 1 / (1 - 1/h) than the
        # renderer's normalised units (align_corners=False); the network learns around it, and the
        # consistent grid measured worse part mIoU (results/rig_quality.md, round 4)
        grid = coord_channels(1, h, w, z.device, z.dtype)[0]  # (2, h, w)
        prior = -(grid[None] - self.prior_centres[:, :, None, None]).square().sum(1) / (2 * 0.35**2)  # (m, h, w)
        logits = (z[:, :m] + prior[None]) / self.config.temperature
        heat = torch.softmax(logits.flatten(2), -1).view(N, m, h, w)
        kp = torch.einsum("nmhw,chw->nmc", heat, grid)  # (N, m, 2)
        cs = torch.einsum("nmhw,nmhw->nm", heat, z[:, m:2 * m]), torch.einsum("nmhw,nmhw->nm", heat, z[:, 2 * m:])
        return kp, torch.atan2(cs[1], cs[0]), heat

    def params(self, stack: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        B, V, C, H, W = _check_stack(stack, cfg)
        kp, ang, _ = self.keypoints(stack.reshape(B * V, C, H, W))
        kp, ang = kp.view(B, V, -1, 2), ang.view(B, V, -1)
        dphi = ang[:, :1] - ang[:, 1:]  # (B, n, m) bind minus target orientation
        c, s = dphi.cos(), dphi.sin()
        pt, pb = kp[:, 1:], kp[:, :1].expand_as(kp[:, 1:])  # (B, n, m, 2)
        ax = pb[..., 0] - (c * pt[..., 0] - s * pt[..., 1])
        ay = pb[..., 1] - (s * pt[..., 0] + c * pt[..., 1])
        return torch.stack([dphi, ax, ay], -1)  # (B, n, m, 3): θ, Δx, Δy of T⁻¹_norm

    def forward(self, stack: torch.Tensor) -> torch.Tensor:
        p = self.params(stack)
        H, W = stack.shape[-2:]
        return transforms.to_pixel(transforms.rigid(p[..., 0], p[..., 1], p[..., 2]), H, W)


class NetworkB(nn.Module):
    """Input stack -> inverse transforms `tinv (B, n, m, 2, 3)`. See the module docstring."""

    def __init__(self, config: NetworkBConfig | None = None, seed: int | None = None, **kw):
        super().__init__()
        cfg = config or NetworkBConfig(**kw)
        if cfg.m < 1 or cfg.n < 1:
            raise ValueError(f"m and n must be >= 1, got m={cfg.m}, n={cfg.n}")
        if cfg.transform not in ("rigid", "affine"):
            raise ValueError(f"transform must be 'rigid' or 'affine', got {cfg.transform!r}")
        if cfg.init not in ("random", "identity"):
            raise ValueError(f"init must be 'random' or 'identity', got {cfg.init!r}")
        if cfg.design not in ("regress", "keypoints"):
            raise ValueError(f"design must be 'regress' or 'keypoints', got {cfg.design!r}")
        self.config = cfg
        w = cfg.width
        cin = (cfg.n + 1) * cfg.in_channels + (2 if cfg.coords else 0)
        self.features = nn.Sequential(
            _conv(cin, w, norm=cfg.norm), nn.MaxPool2d(2),
            _conv(w, 2 * w, norm=cfg.norm), nn.MaxPool2d(2),
            _conv(2 * w, 4 * w, norm=cfg.norm), nn.MaxPool2d(2),
            _conv(4 * w, 4 * w, norm=cfg.norm), nn.AdaptiveAvgPool2d(4),
        )
        self.k = 3 if cfg.transform == "rigid" else 6
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(4 * w * 16, 256), nn.ReLU(inplace=True),
                                nn.Linear(256, cfg.n * cfg.m * self.k))
        self.reset_output(seed)

    def reset_output(self, seed: int | None = None):
        """Initialise the last layer: small weights, and a bias that is the identity or random transforms."""
        cfg, last = self.config, self.fc[-1]
        g = torch.Generator().manual_seed(seed) if seed is not None else None
        with torch.no_grad():
            last.weight.mul_(0.01)
            bias = torch.zeros(cfg.n, cfg.m, self.k)
            if cfg.init == "random":
                u = lambda *shape: 2 * torch.rand(*shape, generator=g) - 1
                if cfg.transform == "rigid":
                    bias[..., 0] = cfg.init_angle * u(cfg.n, cfg.m)
                    bias[..., 1:] = cfg.init_shift * u(cfg.n, cfg.m, 2)
                else:
                    th = cfg.init_angle * u(cfg.n, cfg.m)
                    bias[..., 0], bias[..., 1] = th.cos() - 1, -th.sin()
                    bias[..., 3], bias[..., 4] = th.sin(), th.cos() - 1
                    bias[..., 2], bias[..., 5] = cfg.init_shift * u(cfg.n, cfg.m), cfg.init_shift * u(cfg.n, cfg.m)
            last.bias.copy_(bias.flatten())

    def params(self, stack: torch.Tensor) -> torch.Tensor:
        """Raw outputs `(B, n, m, 3)` (θ, Δx, Δy) or `(B, n, m, 6)` (affine offsets from the identity)."""
        cfg = self.config
        B, V, C, H, W = _check_stack(stack, cfg)
        x = stack.reshape(B, V * C, H, W)
        if cfg.coords:
            x = torch.cat([x, coord_channels(B, H, W, x.device, x.dtype)], 1)
        return self.fc(self.features(x)).view(B, cfg.n, cfg.m, self.k)

    def forward(self, stack: torch.Tensor) -> torch.Tensor:
        """`stack (B, n+1, C, S, S)` (bind first) -> `tinv (B, n, m, 2, 3)` pixel-space inverse transforms."""
        p = self.params(stack)
        H, W = stack.shape[-2:]
        if self.config.transform == "rigid":
            tinv_norm = transforms.rigid(p[..., 0], p[..., 1], p[..., 2])  # (B, n, m, 2, 3)
        else:
            tinv_norm = transforms.identity(dtype=p.dtype, device=p.device) + p.view(*p.shape[:-1], 2, 3)
        return transforms.to_pixel(tinv_norm, H, W)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["NetworkA", "NetworkAConfig", "bind_segments", "segment_mean", "NetworkB", "NetworkBConfig", "joint_hints", "coord_channels"]


def make_network_b(config: NetworkBConfig | None = None, seed: int | None = None, **kw) -> nn.Module:
    """Network B of the configured design ("regress": `NetworkB`, "keypoints": `KeypointNetworkB`)."""
    cfg = config or NetworkBConfig(**kw)
    if cfg.design == "keypoints":
        NetworkB(NetworkBConfig(**{**asdict(cfg), "design": "regress"}))  # same argument checks
        return KeypointNetworkB(cfg, seed)
    return NetworkB(cfg, seed)
