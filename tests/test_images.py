"""The reader of characters' pictures (`images`): formats, framing as in training, the weights back in the picture's frame,
and the bad inputs the commands end cleanly on."""

import struct
import zlib

import numpy as np
import pytest
import torch
from helpers import SMALL, straight_rgba
from PIL import Image

from deeprig_lite import characters, cli, images, recipes, runs, training


def png16(path, rgba16: np.ndarray) -> None:
    """A 16-bit RGBA PNG written by hand (Pillow writes 8-bit RGBA only)."""
    H, W, _ = rgba16.shape
    raw = b"".join(b"\x00" + rgba16[y].astype(">u2").tobytes() for y in range(H))
    chunk = lambda kind, data: struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 16, 6, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def character():
    return characters.generate(1, characters.CharacterConfig(size=32), seed=3)["bind"][0]  # (4, 32, 32)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    training.train(recipes.TrainConfig(max_steps=2, **{**SMALL, "size": 32}), out, quiet=True)  # a streamed run
    return out


def test_a_character_framed_as_in_training_is_read_back_unchanged(character):
    framing = images.framing_of(character[None])
    picture = images.Picture(straight_rgba(character)[..., :3], straight_rgba(character)[..., 3], 255)
    framed = images.frame(picture, 32, framing)
    assert framed.side == pytest.approx(32) and framed.top == pytest.approx(0) and framed.left == pytest.approx(0)
    # the footprints at the identity's place are the pixels: only the file's 8 bits differ
    torch.testing.assert_close(framed.bind[0], character, atol=1 / 255 + 1e-6, rtol=0)


def test_a_character_anywhere_on_a_large_canvas_is_framed_as_in_training(character, tmp_path):
    framing = images.framing_of(character[None])
    small = straight_rgba(character)
    Image.fromarray(small).save(tmp_path / "small.png")
    big = Image.fromarray(small).resize((32 * 7, 32 * 7), Image.NEAREST)
    canvas = Image.new("RGBA", (900, 600), (0, 0, 0, 0))
    canvas.paste(big, (611, 37))
    canvas.save(tmp_path / "big.png")
    a, b = (images.frame(images.read(tmp_path / f"{name}.png"), 32, framing) for name in ("small", "big"))
    assert b.side == pytest.approx(7 * a.side) and b.top == pytest.approx(37 + 7 * a.top) and b.left == pytest.approx(611 + 7 * a.left)
    torch.testing.assert_close(b.bind, a.bind, atol=1e-5, rtol=0)  # each model pixel is the mean over its footprint: the same
    # weights of the model's frame come back in each picture's own: the big picture's, block-averaged, are the small one's
    w = torch.softmax(3 * torch.randn(5, 4, 4).repeat_interleave(8, 1).repeat_interleave(8, 2), 0)  # (5, 32, 32)
    ws = a.weights_rows(w, 0, 32)  # (5, 32, 32)
    wb = torch.cat([b.weights_rows(w, r, min(600, r + 64)) for r in range(0, 600, 64)], 1)  # (5, 600, 900)
    assert wb.shape == (5, 600, 900)
    inside = torch.as_tensor(b.picture.alpha > 0)
    torch.testing.assert_close(wb.sum(0)[inside], torch.ones(int(inside.sum())), atol=1e-5, rtol=0)  # a partition of unity
    assert float(wb.abs().sum(0)[~inside].max()) == 0  # and zero outside the character
    centres = wb[:, 37 + 3:37 + 224:7, 611 + 3:611 + 224:7]  # the big picture's pixel at each small pixel's centre ...
    torch.testing.assert_close(centres, ws, atol=1e-5, rtol=0)  # ... has the small picture's weights


def test_file_formats_read_as_the_same_character(character, tmp_path):
    rgba = straight_rgba(character)
    Image.fromarray(rgba).save(tmp_path / "c.png")
    want = images.read(tmp_path / "c.png")
    png16(tmp_path / "c16.png", rgba.astype(np.uint16) * 257)  # 16-bit: full scale is 65535, not 255
    Image.fromarray(rgba).save(tmp_path / "c.webp", lossless=True)
    Image.fromarray(rgba).save(tmp_path / "c.tif")
    Image.fromarray(rgba).convert("LA").save(tmp_path / "grey.png")
    Image.fromarray(rgba).quantize(64).save(tmp_path / "palette.png")  # a palette with a transparent index
    for name in ("c16.png", "c.webp", "c.tif"):
        got = images.read(tmp_path / name)
        scale = 255 / got.peak
        assert np.abs(got.alpha * scale - want.alpha).max() <= 1 and np.abs(got.rgb * scale - want.rgb).max() <= 1, name
    grey = images.read(tmp_path / "grey.png")
    assert grey.rgb.shape == rgba.shape[:2] + (3,) and np.array_equal(grey.alpha, rgba[..., 3]) and (grey.rgb[..., 0] == grey.rgb[..., 2]).all()
    pal = images.read(tmp_path / "palette.png")
    assert ((pal.alpha > 0) == (rgba[..., 3] > 0)).mean() > 0.97
    assert not want.note  # the alpha was there: nothing keyed


def test_a_picture_without_alpha_is_keyed_on_its_plain_border_and_a_busy_one_refused(character, tmp_path):
    rgba = straight_rgba(character)
    white = Image.new("RGB", (200, 160), (250, 250, 250))
    white.paste(Image.fromarray(rgba).resize((96, 96), Image.NEAREST), (60, 30), Image.fromarray(rgba).resize((96, 96), Image.NEAREST))
    white.save(tmp_path / "c.jpg", quality=95)
    got = images.read(tmp_path / "c.jpg")
    assert "removed the plain background" in got.note
    truth = np.zeros((160, 200), bool)
    truth[30:126, 60:156] = np.asarray(Image.fromarray(rgba[..., 3]).resize((96, 96), Image.NEAREST)) > 0
    keyed = got.alpha > 127
    assert (keyed & truth).sum() / (keyed | truth).sum() > 0.9  # the keyed character is the character
    busy = (np.random.default_rng(0).random((100, 100, 3)) * 255).astype(np.uint8)
    Image.fromarray(busy).save(tmp_path / "busy.png")
    with pytest.raises(images.ImageError, match="not one plain colour"):
        images.read(tmp_path / "busy.png")


def _cli(capsys, *args) -> tuple:
    code = cli.main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_weights_of_a_picture_come_in_its_own_frame(run, character, tmp_path, capsys):
    rgba = straight_rgba(character)
    canvas = Image.new("RGBA", (300, 200), (0, 0, 0, 0))
    canvas.paste(Image.fromarray(rgba).resize((96, 96), Image.NEAREST), (150, 20))
    canvas.save(tmp_path / "me.png")
    code, out, err = _cli(capsys, "weights", "--run", str(run), "--image", str(tmp_path / "me.png"), "--out", str(tmp_path / "w.npz"))
    assert code == 0, err
    assert "the model saw the character at 32x32" in out
    z = np.load(tmp_path / "w.npz")
    w, alpha = z["weights"], np.asarray(canvas)[..., 3]
    assert w.shape == (1, 4, 200, 300) and z["model_weights"].shape == (1, 4, 32, 32)
    assert np.abs(w[0].sum(0)[alpha > 0] - 1).max() < 1e-5 and np.abs(w[0][:, alpha == 0]).max() == 0
    assert Image.open(tmp_path / "w.png").size == (300, 200)
    # the same character framed as in training gets the same weights, in its own frame
    rig, cfg = runs.load_run(run)
    framed = images.frame(images.read(tmp_path / "me.png"), 32, runs.framing(run, cfg))
    Image.fromarray(rgba).save(tmp_path / "small.png")
    code, _, _ = _cli(capsys, "weights", "--run", str(run), "--image", str(tmp_path / "small.png"), "--out", str(tmp_path / "s.npz"))
    small = np.load(tmp_path / "s.npz")
    assert code == 0 and framed.side == pytest.approx(3 * small["square"][2])
    pooled = w[0, :, 20:116, 150:246].reshape(4, 32, 3, 32, 3).mean((2, 4))
    opaque = rgba[..., 3] == 255
    assert np.abs(pooled - small["weights"][0]).max(0)[opaque].mean() < 0.03


def test_bad_input_ends_with_one_line_and_writes_nothing(run, character, tmp_path, capsys):
    Image.fromarray(np.zeros((40, 40, 4), np.uint8)).save(tmp_path / "empty.png")
    (tmp_path / "zero.png").write_bytes(b"")
    (tmp_path / "notes.png").write_text("not an image")
    Image.fromarray(straight_rgba(character)).save(tmp_path / "ok.png")
    other = tmp_path / "other"  # a run whose config no longer fits its checkpoint
    other.mkdir()
    (other / "checkpoints").mkdir()
    (other / "checkpoints" / "last.pt").write_bytes((run / "checkpoints" / "last.pt").read_bytes())
    (other / "config.json").write_text((run / "config.json").read_text().replace('"m": 4', '"m": 6'))
    cases = [  # (run, image, out, what the one line says)
        (run, "empty.png", "w.npz", "no character"),
        (run, "zero.png", "w.npz", "empty (0 bytes)"),
        (run, "notes.png", "w.npz", "cannot read"),
        (run, "missing.png", "w.npz", "no image file"),
        (tmp_path / "no-run", "ok.png", "w.npz", "not a run directory"),
        (other, "ok.png", "w.npz", "does not fit"),
        (run, "ok.png", "w.txt", "must be a .npz"),
    ]
    for run_dir, image, out, says in cases:
        for command in ("weights", "animate"):
            target = tmp_path / ("a.gif" if command == "animate" else out)
            if command == "animate" and out != "w.npz":
                continue
            code, _, err = _cli(capsys, command, "--run", str(run_dir), "--image", str(tmp_path / image), "--out", str(target))
            assert code == 2 and says in err and err.count("\n") == 1 and "Traceback" not in err, (command, image, err)
            assert not target.exists() and not list(tmp_path.glob("*.tmp*")), (command, image)


def test_the_weights_file_is_whole_or_absent(run, character, tmp_path, monkeypatch):
    picture = images.Picture(straight_rgba(character)[..., :3], straight_rgba(character)[..., 3], 255)
    framed = images.frame(picture, 32, images.framing_of(character[None]))
    w = torch.softmax(torch.randn(4, 32, 32), 0)

    def broken(self, weights, r0, r1):
        raise OSError("disk full")

    monkeypatch.setattr(images.Framed, "weights_rows", broken)
    with pytest.raises(OSError, match="disk full"):
        images.write_weights(tmp_path / "w.npz", framed, w)
    assert list(tmp_path.iterdir()) == []
