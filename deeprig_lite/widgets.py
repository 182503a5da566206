"""Interactive posing with ipywidgets: one rotation slider per joint, a root translation, a joint
picker that highlights its weight channel, reset / random buttons, a choice of weights source and of
skinning method, overlays — and a live image that redraws on every change.

`PoseWidget` is plain Python around its widgets, so it can be driven and checked without a browser:
set `w.sliders[name].value = 30` and read `w.last_image`. ipywidgets swallows exceptions raised in
callbacks; here every callback reports its error in the visible `w.error` line (and the log).
"""

import io
import logging
import math
import time

import numpy as np
import torch

from . import rigging, skinning, transforms, viz

log = logging.getLogger(__name__)
SKINNING = {"exact LBS": "lbs", "Eq. 3.2": "eq32", "DQS": "dqs"}


def _compose(img: torch.Tensor) -> np.ndarray:
    """Premultiplied `(C, H, W)` -> uint8 RGB over white."""
    rgb = viz.to_display(img, background=(1.0, 1.0, 1.0)) if img.shape[0] == 4 else viz.to_display(img)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def _draw_skeleton(canvas: np.ndarray, joints: np.ndarray, parents, scale: int, colour=(20, 20, 20), highlight=None):
    from skimage.draw import disk, line

    H, W = canvas.shape[:2]
    pts = (np.asarray(joints) + 0.5) * scale
    for c, p in enumerate(parents):
        if p >= 0:
            rr, cc = line(int(pts[p, 1]), int(pts[p, 0]), int(pts[c, 1]), int(pts[c, 0]))
            ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
            canvas[rr[ok], cc[ok]] = colour
    for j, (x, y) in enumerate(pts):
        rr, cc = disk((y, x), max(2, scale), shape=(H, W))
        canvas[rr, cc] = (220, 30, 30) if j == highlight else colour


class PoseWidget:
    """Pose rigs live. rigs: one `rigging.Rig` or a dict {weights source name: Rig}."""

    def __init__(self, rigs, scale: int = 3, max_angle: float = 180.0, random_angle: float = 40.0, seed: int = 0):
        import ipywidgets as W

        self.rigs = {"rig": rigs} if isinstance(rigs, rigging.Rig) else dict(rigs)
        if not self.rigs:
            raise ValueError("pose_widget needs at least one rig")
        self.scale, self.max_angle, self.random_angle = scale, max_angle, random_angle
        self.rng = np.random.default_rng(seed)
        self.angles = {}  # degrees by joint name, kept across sources
        self.last_image = None  # (C, H, W) premultiplied render of the last redraw
        self.last_T = None  # (P, 2, 3) the joints' world transforms of the last render
        self.last_png = b""
        self.redraw_ms = []
        self._suspend = False
        self.error = W.HTML(value="")
        self.source = W.ToggleButtons(options=list(self.rigs), description="weights")
        self.skinning = W.ToggleButtons(options=list(SKINNING), description="skinning")
        self.show_skeleton = W.Checkbox(value=True, description="skeleton")
        self.show_weights = W.Checkbox(value=False, description="weights")
        self.joint = W.Dropdown(options=[], description="joint")
        self.reset_button = W.Button(description="reset")
        self.random_button = W.Button(description="random pose")
        self.tx = W.FloatSlider(min=-0.5, max=0.5, step=0.01, value=0.0, description="root x")
        self.ty = W.FloatSlider(min=-0.5, max=0.5, step=0.01, value=0.0, description="root y")
        self.image = W.Image(format="png")
        self.slider_box = W.VBox()
        self.sliders = {}
        for w in (self.skinning, self.show_skeleton, self.show_weights, self.joint, self.tx, self.ty):
            w.observe(self._guard(self._on_change), names="value")
        self.source.observe(self._guard(self._on_source), names="value")
        self.reset_button.on_click(self._guard(lambda _: self.reset()))
        self.random_button.on_click(self._guard(lambda _: self.random_pose()))
        self.widget = W.HBox([self.image, W.VBox([self.source, self.skinning, W.HBox([self.show_skeleton, self.show_weights]),
                                                  self.joint, W.HBox([self.reset_button, self.random_button]), self.tx, self.ty,
                                                  self.slider_box, self.error])])
        self._build_sliders()
        self.redraw()

    # ---------------------------------------------------------------------------------------------
    def _guard(self, fn):
        """Run a callback; show any exception in the error line instead of losing it."""

        def wrapped(*a, **k):
            try:
                fn(*a, **k)
                self.error.value = ""
            except Exception as e:  # noqa: BLE001 - reported to the person, not swallowed
                log.exception("pose widget callback failed")
                self.error.value = f"<span style='color:#c00'>error: {type(e).__name__}: {e}</span>"

        return wrapped

    @property
    def rig(self) -> rigging.Rig:
        return self.rigs[self.source.value]

    def _build_sliders(self):
        import ipywidgets as W

        names = self.rig.skeleton.names
        self.sliders = {}
        for name in names:
            s = W.FloatSlider(min=-self.max_angle, max=self.max_angle, step=1.0, value=self.angles.get(name, 0.0), description=name,
                              continuous_update=True)
            s.observe(self._guard(self._on_slider), names="value")
            self.sliders[name] = s
        self.slider_box.children = list(self.sliders.values())
        self._suspend = True
        self.joint.options = names
        self._suspend = False

    def _on_slider(self, change):
        owner = change["owner"]
        self.angles[owner.description] = float(change["new"])
        if not self._suspend:
            self.redraw()

    def _on_change(self, change):
        if not self._suspend:
            self.redraw()

    def _on_source(self, change):
        self._build_sliders()
        self.redraw()

    # ---------------------------------------------------------------------------------------------
    def pose_angles(self) -> torch.Tensor:
        """Current local angles `(P,)` in radians, in the active rig's joint order."""
        return torch.tensor([math.radians(self.sliders[n].value) for n in self.rig.skeleton.names])

    def set_angles(self, degrees: dict):
        """Set several sliders at once (one redraw)."""
        self._suspend = True
        try:
            for name, v in degrees.items():
                self.sliders[name].value = v
                self.angles[name] = float(v)
        finally:
            self._suspend = False
        self.redraw()

    def reset(self):
        self.set_angles({n: 0.0 for n in self.sliders})
        self._suspend = True
        self.tx.value = self.ty.value = 0.0
        self._suspend = False
        self.redraw()

    def random_pose(self):
        self.set_angles({n: float(self.rng.uniform(-self.random_angle, self.random_angle)) for n in self.sliders})

    def render(self) -> torch.Tensor:
        """The posed image `(C, H, W)` for the current controls (no autograd); keeps the joints' world
        transforms in `last_T` for the overlays."""
        rig = self.rig
        S = rig.bind.shape[-1]
        with torch.no_grad():
            T = rig.pose(self.pose_angles(), torch.tensor([self.tx.value * S, self.ty.value * S]))  # (P, 2, 3)
            self.last_T = T
            method = SKINNING[self.skinning.value]
            b, w = rig.bind[None], rig.weights[None]
            if method == "eq32":
                return skinning.render_eq32(b, w, transforms.invert(T)[None, None], check=False)[0, 0]
            return skinning.render_skinned(b, w, T[None, None], method=method, max_supersample=2)[0, 0]

    def redraw(self):
        t0 = time.perf_counter()
        img = self.render()
        self.last_image = img
        rgb = _compose(img)
        rig = self.rig
        T = self.last_T
        if self.show_weights.value:
            with torch.no_grad():
                moved = skinning.render_eq32(rig.weights[None], rig.weights[None], transforms.invert(T)[None, None], check=False)[0, 0]
            col = viz.colorize_weights(moved, img[3] if img.shape[0] == 4 else None)
            if self.joint.value in rig.skeleton.names:
                j = rig.skeleton.names.index(self.joint.value)
                col = col * 0.5 + 0.5 * np.clip(moved[j].numpy()[..., None] * np.array([1.0, 0.2, 0.2]), 0, 1)
            rgb = (np.clip(col, 0, 1) * 255).astype(np.uint8)
        rgb = np.repeat(np.repeat(rgb, self.scale, 0), self.scale, 1)
        if self.show_skeleton.value:
            posed = transforms.apply(T, torch.as_tensor(rig.skeleton.joints)[:, None]).squeeze(1).numpy()
            hl = rig.skeleton.names.index(self.joint.value) if self.joint.value in rig.skeleton.names else None
            _draw_skeleton(rgb, posed, rig.skeleton.parents, self.scale, highlight=hl)
        import imageio.v3 as iio

        buf = io.BytesIO()
        iio.imwrite(buf, rgb, extension=".png")
        self.last_png = buf.getvalue()
        self.image.value = self.last_png
        self.redraw_ms.append(1e3 * (time.perf_counter() - t0))


def pose_widget(rigs, **kw) -> PoseWidget:
    """Build the posing widget (display it with `display(w.widget)`); see `PoseWidget`."""
    return PoseWidget(rigs, **kw)
