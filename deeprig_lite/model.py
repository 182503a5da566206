"""The two networks as one model (`RigModel`): Network A and Network B, how their moved layers combine, and the
boundary band's re-cut of the weights a finished rig gives. One module, so that DistributedDataParallel sees one
forward: a training iteration's loss (Fig. 3-13).

Not to be confused with `rigging.Rig`, a posable character made from the weights.
"""

import warnings

import torch
import torch.nn as nn

from . import networks, procedure, refinement


class RigModel(nn.Module):
    """Network A + Network B of a `recipes.TrainConfig` (resolved); `forward(stack)` is one training iteration's loss."""

    def __init__(self, cfg, in_channels: int = 4):
        super().__init__()
        self.net_a = networks.NetworkA(m=cfg.m, in_channels=in_channels, fraction=cfg.fraction, activation=cfg.activation,
                                       mask=cfg.mask, segments=cfg.a_segments)
        self.net_b = networks.make_network_b(m=cfg.m, n=cfg.n, in_channels=in_channels, transform=cfg.transform,
                                             init=cfg.init, design=cfg.b_design, seed=cfg.seed, read_size=cfg.b_read_size)
        self.band = cfg.a_band  # the radius of the band's re-cut of the weights (`attachment_weights(band=True)`)
        self.gate = cfg.a_gate  # the pooling gate of those weights (`networks.pooling_gate`; 0: always pooled)
        self.vote = cfg.a_vote  # the colour regions' vote on them (`refinement.region_vote`, where `refinement.votes`)
        self.composite = cfg.composite
        if self.composite == "normalized" and in_channels != 4 and not cfg.mask:
            warnings.warn("opaque (3-channel) images carry no coverage to normalise by: using Eq. 3.2's sum", stacklevel=2)
            self.composite = "sum"

    def attachment_weights(self, bind: torch.Tensor, band: bool = True):
        """Network A's weights of `bind (B, C, S, S)` -> `(B, m, S, S)` (with a mask head, `(weights, mask)`); with `band`,
        in eval mode, the weights a finished rig gives: pooled over superpixels only where that agrees with the network's
        own per-pixel labels (`networks.pooling_gate`, where this rig has a gate), then the boundary band re-cut by colour
        (`refinement.band_recut`, where this rig has a radius), then, where this rig votes and no colour region of the bind
        image holds more than two of its channels (`refinement.votes`), each colour region's stray pixels given to the channel
        at home there (`refinement.region_vote`). Training and the events after training read Network A's own weights
        (`band=False`)."""
        if not (band and not self.training):
            return self.net_a(bind)
        gated = self.net_a.config.segments > 0 and self.gate
        if gated:
            pooled, own, mask = self.net_a.pooled_and_own(bind)  # (B, m, S, S) twice, (B, 1, S, S) or None
            w = torch.cat([pooled, own])  # (2B, m, S, S): both re-cut in one batch
        else:
            a = self.net_a(bind)
            w, mask = a if isinstance(a, tuple) else (a, None)
        if self.band:
            w = refinement.band_recut(bind.repeat(len(w) // len(bind), 1, 1, 1), w, self.band)
        if gated:
            w = networks.pooling_gate(bind, *w.chunk(2), self.gate)
        if self.vote:  # only where `refinement.votes`, read from the same colour regions
            w = refinement.region_vote(bind, w, gated=True)
        return w if mask is None else (w, mask)

    def procedure(self, stack: torch.Tensor, band: bool = True) -> procedure.ProcedureOutput:
        """Procedure A (Fig. 3-12) with this rig's networks and compositing; with `band`, in eval mode, on the weights the rig
        gives (`attachment_weights`), else on Network A's own."""
        return procedure.procedure_a(self.attachment_weights if band else self.net_a, self.net_b, stack, composite=self.composite)

    def forward(self, stack: torch.Tensor, **options):
        """`procedure.training_loss` of this rig's networks, with its compositing; `options` are that function's keyword
        arguments (`regularizer`, `generator`)."""
        return procedure.training_loss(self.net_a, self.net_b, stack, composite=self.composite, **options)
