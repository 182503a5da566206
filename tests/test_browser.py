"""The posing widgets in a real browser, where students use them: Voilà serves the posing notebook (notebook 11, smoke
size) on localhost to headless Chromium (Debian's `chromium`, driven by playwright through `executable_path`: playwright's
own browser download is out of reach). A joint slider moved in the page redraws the picture and leaves no error line; a
callback that fails shows its red error line in the page (ipywidgets would swallow the exception; `widgets.PoseWidget`
reports it). Skipped only where Voilà, playwright or a chromium cannot be had; CI installs them (`.ci/run`, the dev extra),
and there a missing one fails instead.
"""

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deeprig_lite import export

ROOT = Path(__file__).resolve().parent.parent


def _missing() -> str | None:
    for module in ("voila", "playwright"):
        try:
            __import__(module)
        except ImportError:
            return f"{module} is not installed (pip install -e '.[dev]')"
    return None if export.find_chromium() else "no chromium (apt-get install chromium)"


MISSING = _missing()
pytestmark = pytest.mark.skipif(MISSING is not None and not os.environ.get("CI"), reason=f"no browser test here: {MISSING}")

FAILING_NOTEBOOK = '''
# %%
from IPython.display import display
from deeprig_lite import characters, rigging, widgets

d = characters.generate(1, characters.CharacterConfig(size=32), seed=11)
rig = rigging.Rig(d["bind"][0], characters.idealised_weights(d["parts"])[0], characters.skeleton_of(d, 0))
w = widgets.pose_widget(rig, scale=4)
render = w.render


def failing():  # a callback that fails: the render raises once a joint is off zero
    if any(s.value for s in w.sliders.values()):
        raise RuntimeError("the render failed on purpose")
    return render()


w.render = failing
display(w.widget)
'''


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Voila:
    """`voila NOTEBOOK` on a free localhost port, as a context manager; `url` once it answers."""

    def __init__(self, notebook: Path, tmp: Path):
        self.notebook, self.tmp, self.port = notebook, tmp, _free_port()
        self.url = f"http://127.0.0.1:{self.port}/"

    def __enter__(self):
        env = {**os.environ, "DEEPRIG_SMOKE": "1", "DEEPRIG_THREADS": "1", "MPLBACKEND": "Agg",
               "DEEPRIG_FIG_DIR": str(self.tmp / "figures"), "JUPYTER_RUNTIME_DIR": str(self.tmp / "runtime")}
        self.log = open(self.tmp / "voila.log", "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "voila", str(self.notebook), "--no-browser", f"--port={self.port}",
                                      "--Voila.ip=127.0.0.1", "--show_tracebacks=True"],
                                     cwd=self.notebook.parent, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.time() + 60
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"voila exited with {self.proc.returncode}: {(self.tmp / 'voila.log').read_text()[-2000:]}")
            try:  # the server listens (a page request would run the notebook)
                socket.create_connection(("127.0.0.1", self.port), timeout=2).close()
                return self
            except OSError:
                time.sleep(0.3)
        raise RuntimeError("voila did not answer in 60 s")

    def __exit__(self, *exc):
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def _notebook(py: Path, tmp: Path) -> Path:
    """The .ipynb of a py:percent notebook (jupytext), in `tmp`."""
    out = tmp / (py.stem + ".ipynb")
    subprocess.run([sys.executable, "-m", "jupytext", "--quiet", "--to", "ipynb", "-o", str(out), str(py)], check=True)
    return out


@pytest.fixture
def page():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=export.find_chromium(), args=["--no-sandbox"])
        try:
            yield browser.new_page(viewport={"width": 1400, "height": 1000})
        finally:
            browser.close()


def _slider(page, name: str):
    """The first FloatSlider in the page whose description is `name`."""
    return page.locator(".widget-slider", has=page.locator(".widget-label", has_text=name)).first


def _set(slider, value: float) -> None:
    """Type `value` into the slider's readout and press Enter, as a person does."""
    readout = slider.locator(".widget-readout")
    readout.click()
    readout.press("Control+A")
    readout.type(str(value))
    readout.press("Enter")


def _image_changes(page, image, before: bytes, timeout: float = 30.0) -> bytes:
    """The widget image's screenshot, once it differs from `before` (the kernel redraws and sends a new PNG)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        now = image.screenshot()
        if now != before:
            return now
        page.wait_for_timeout(200)
    raise AssertionError(f"the picture did not change in {timeout} s")


def test_moving_a_joint_slider_in_the_posing_notebook_redraws_the_picture(tmp_path, page):
    nb = _notebook(ROOT / "notebooks" / "11_interactive_posing.py", tmp_path)
    with Voila(nb, tmp_path) as server:
        page.goto(server.url, timeout=300_000, wait_until="load")  # Voilà runs the whole notebook before it sends the page
        slider = _slider(page, "l_forearm")
        slider.wait_for(state="visible", timeout=120_000)
        image = page.locator("img.widget-image").first
        image.wait_for(state="visible", timeout=60_000)
        page.wait_for_timeout(500)
        before = image.screenshot()
        assert not slider.locator(".widget-readout").inner_text().strip().startswith("90")
        _set(slider, 90)
        after = _image_changes(page, image, before)
        assert slider.locator(".widget-readout").inner_text().strip().startswith("90")
        # the change is the character's, not a stray pixel: a good part of the picture moved
        from io import BytesIO

        import numpy as np
        from PIL import Image

        a, b = (np.asarray(Image.open(BytesIO(x)).convert("RGB"), dtype=np.int16) for x in (before, after))
        assert a.shape == b.shape and (np.abs(a - b).max(-1) > 30).mean() > 0.005
        assert page.locator("text=error:").count() == 0, "an error line is showing"
        assert "Traceback" not in page.content()


def test_a_failing_callback_shows_its_red_error_line_in_the_page(tmp_path, page):
    py = tmp_path / "failing.py"
    py.write_text(FAILING_NOTEBOOK)
    nb = _notebook(py, tmp_path)
    with Voila(nb, tmp_path) as server:
        page.goto(server.url, timeout=300_000, wait_until="load")
        slider = _slider(page, "l_forearm")
        slider.wait_for(state="visible", timeout=120_000)
        assert page.locator("text=error:").count() == 0  # nothing has failed yet
        _set(slider, 45)
        line = page.locator("span", has_text="error: RuntimeError: the render failed on purpose")
        line.wait_for(state="visible", timeout=30_000)
        colour = line.evaluate("e => getComputedStyle(e).color")
        assert colour == "rgb(204, 0, 0)", colour  # the red of the error line (#c00)
        _set(slider, 0)  # the next callback that succeeds clears it
        line.wait_for(state="hidden", timeout=30_000)
