"""The `deeprig-lite` command line (also `python -m deeprig_lite`).

Subcommands:
  demo            train on streamed characters, evaluate on held-out ones, write figures and an animation
  make-dataset a  write a Dataset A file (procedural characters with ground truth)
  make-dataset b  write a Dataset B file from real footage (Algorithm 2)
  train           train Network A and Network B (a dataset file, or --stream)
  weights         attachment weights of a trained run for a dataset file or one image
  evaluate        part metrics, baselines and rig error of a trained run on a file with ground truth
  animate         rig one image from its generated weights and animate it
  export          a character's rig as glTF 2.0 (.glb/.gltf) or a Spine 4.x skeleton (.json + .atlas + .png)
  notebook NAME   execute one of the teaching notebooks at full size and keep its figures
"""

import argparse
import os
import sys
from pathlib import Path

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


def find_notebook(name: str, folder: Path = NOTEBOOK_DIR) -> Path:
    """`01`, `01_lbs_and_its_approximation` or a path -> the notebook's `.py` file."""
    p = Path(name)
    if p.suffix == ".py" and p.exists():
        return p
    matches = sorted(folder.glob(f"{name}*.py")) if folder.is_dir() else []
    if len(matches) != 1:
        have = ", ".join(sorted(q.stem for q in folder.glob("[0-9]*.py"))) or "none"
        what = "no notebook" if not matches else f"{len(matches)} notebooks"
        raise UserError(f"{what} matching {name!r} in {folder} (have: {have})")
    return matches[0]


def run_notebook(path: Path, out: Path, smoke: bool = False, timeout: int = 3600) -> Path:
    """Execute a py:percent notebook with its figures written to `out`; returns the executed .ipynb."""
    try:
        import jupytext
        from nbclient import NotebookClient
    except ImportError as e:  # pragma: no cover - depends on the install
        raise UserError(f"running notebooks needs jupytext and nbclient: pip install -e '.[notebooks]' ({e})") from e
    out.mkdir(parents=True, exist_ok=True)
    nb = jupytext.read(path)
    os.environ["DEEPRIG_FIG_DIR"] = str(out.resolve())
    os.environ["DEEPRIG_SMOKE"] = "1" if smoke else "0"
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    try:
        client.execute()
    finally:
        target = out / (path.stem + ".ipynb")
        import nbformat

        nbformat.write(nb, target)
    return target


def _cmd_notebook(args) -> int:
    path = find_notebook(args.name)
    out = Path(args.out) if args.out else Path("runs/notebooks") / path.stem
    print(f"running {path} ({'smoke' if args.smoke else 'full'} size); figures -> {out}/", flush=True)
    target = run_notebook(path, out, smoke=args.smoke)
    figs = sorted(out.glob("*.png"))
    print(f"done: {target} and {len(figs)} figures:")
    for f in figs:
        print(f"  {f}")
    return 0


def _cmd_make_dataset(args) -> int:
    from . import characters

    if args.kind == "a":
        cfg = characters.CharacterConfig(size=args.size, n=args.n, alpha=args.alpha, coupling=args.coupling,
                                         shift=args.shift, background=args.background, paint=args.paint, poses=args.poses)
        bg_image = None
        if args.background == "image":
            if not args.background_image:
                raise UserError("--background image needs --background-image FILE")
            import imageio.v3 as iio

            bg_image = iio.imread(args.background_image)
        try:
            characters.make_dataset_a(args.out, args.samples, cfg, seed=args.seed, force=args.force, quiet=args.quiet,
                                      background_image=bg_image)
        except (ValueError, FileNotFoundError) as e:
            raise UserError(str(e)) from e
        return 0
    if args.kind == "b":
        from . import video

        if bool(args.video) == bool(args.frames):
            raise UserError("give exactly one of --video FILE or --frames DIR")
        if bool(args.batches) == bool(args.batch):
            raise UserError("give the frame batches with --batches FILE.json|csv or --batch NEUTRAL PREFIX SUFFIX SAMPLES")
        settings = video.KeySettings(method=args.method, key_colour=tuple(args.key_colour), components=args.components,
                                     background=args.background_model,
                                     **({"softness": 10.0} if args.method == "median" else {}))
        try:
            video.make_dataset_b(args.video or args.frames, args.batches or [tuple(args.batch)], args.out, size=args.size,
                                 n=args.n, seed=args.seed, settings=settings, margin=args.margin, max_frames=args.max_frames,
                                 quiet=args.quiet)
        except (ValueError, FileNotFoundError) as e:
            raise UserError(str(e)) from e
        return 0
    raise UserError(f"unknown dataset kind {args.kind!r}")


def _load_run(run_dir):
    from . import runs

    try:
        return runs.load_run(run_dir)
    except (FileNotFoundError, runs.TrainingError) as e:
        raise UserError(str(e)) from e


def _load_data(path, need_gt=False):
    from . import dataset

    try:
        arrays = dataset.load(path)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(str(e)) from e
    if need_gt and "parts" not in arrays:
        raise UserError(f"{path} has no ground truth (parts, joints, ...): evaluation needs a Dataset A file")
    return arrays


def _check_size(cfg, S, what):
    if cfg.size != S:
        raise UserError(f"size mismatch: the model was trained at {cfg.size}x{cfg.size}, {what} is {S}x{S}")


def _read_character(path, run_dir, cfg, rig):
    """A character's picture framed for the run's rig (`images`), with what the reader did said on stderr."""
    from . import images, runs

    if rig.net_a.config.in_channels != 4:
        raise UserError(f"the run in {run_dir} was trained on {rig.net_a.config.in_channels}-channel images; a character's picture "
                        f"needs a run trained on RGBA characters")
    try:
        picture = images.read(path)
        framed = images.frame(picture, cfg.size, runs.framing(run_dir, cfg))
    except images.ImageError as e:
        raise UserError(str(e)) from e
    if picture.note:
        print(f"deeprig-lite: {path}: {picture.note}", file=sys.stderr)
    print(f"{path}: {framed.describe()}")
    return framed


def _cmd_train(args) -> int:
    from . import recipes, runs, training

    if bool(args.data) == bool(args.stream):
        raise UserError("give exactly one of --data FILE.npz or --stream")
    if args.data and not Path(args.data).exists():
        raise UserError(f"no dataset file at {args.data}")
    if args.m < 1:
        raise UserError(f"--m must be >= 1, got {args.m}")
    fields = dict(recipe=args.recipe, data=args.data, m=args.m, size=args.size, n=args.n, max_minutes=args.max_minutes,
                  max_steps=args.max_steps, seed=args.seed, epochs=args.epochs, mask=args.mask,
                  lock_b_epochs=args.lock_b_epochs, lock_mask_epochs=args.lock_mask_epochs, start=args.start)
    for k in ("lr", "batch_size", "steps_per_epoch", "regularizer", "alpha", "coupling", "paint", "poses"):
        if getattr(args, k) is not None:
            fields[k] = getattr(args, k)
    fields["processes"] = args.processes  # None: training.auto_processes
    try:
        cfg = recipes.TrainConfig(**fields)
        res = training.train(cfg, args.out, resume=args.resume, quiet=args.quiet)
    except (ValueError, runs.TrainingError) as e:
        raise UserError(str(e)) from e
    h = res["history"][-1] if res["history"] else {}
    if training.dist_info()[0] != 0:  # under torchrun the first process speaks for all
        return 0
    print(f"{res['stopped']} after {res['step']} steps: test loss {h.get('test_loss', float('nan')):.5f}, "
          f"part mIoU {h.get('part_miou', float('nan')):.3f}; run in {args.out}")
    return 0


def _cmd_weights(args) -> int:
    import numpy as np

    from . import dataset, images, metrics, runs

    rig, cfg = _load_run(args.run)
    if bool(args.data) == bool(args.image):
        raise UserError("give exactly one of --data FILE.npz or --image PNG")
    out = Path(args.out)
    if out.suffix != ".npz":
        raise UserError(f"--out must be a .npz file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.data:
        arrays = _load_data(args.data)
        _check_size(cfg, arrays["bind"].shape[1], args.data)
        w = metrics.learned_weights(rig, dataset.from_uint8(arrays["bind"]))
        with runs.atomic_path(out) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, weights=w.numpy().astype(np.float32))
        print(f"wrote {out}: weights {tuple(w.shape)} (partition of unity, max |sum - 1| = {(w.sum(1) - 1).abs().max():.1e})")
        return 0
    framed = _read_character(args.image, args.run, cfg, rig)
    w = metrics.learned_weights(rig, framed.bind)[0]  # (m, S, S) in the model's frame
    shape = images.write_weights(out, framed, w)
    print(f"wrote {out}: weights {shape} in the image's frame (zero outside the character), model_weights "
          f"{(1, *w.shape)} as the model gave them")
    png = out.with_suffix(".png")
    images.write_colours(png, framed, w)
    print(f"wrote {png}")
    return 0


def _cmd_evaluate(args) -> int:
    import json

    from . import dataset, metrics

    rig, cfg = _load_run(args.run)
    arrays = _load_data(args.data, need_gt=True)
    _check_size(cfg, arrays["bind"].shape[1], args.data)
    N = min(args.limit, arrays["bind"].shape[0]) if args.limit else arrays["bind"].shape[0]
    sample = dataset.to_tensors(arrays, slice(0, N))
    if sample["targets"].shape[1] != cfg.n:
        raise UserError(f"the model's Network B takes n = {cfg.n} targets, {args.data} has {sample['targets'].shape[1]}")
    res = metrics.compare_methods(rig, sample, poses=args.poses)
    res["data"] = {"file": str(args.data), "samples": N}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2))
    from .demo import summary_table

    print(summary_table(res))
    print(f"wrote {args.out}")
    return 0


def _cmd_animate(args) -> int:
    import torch

    from . import metrics, rigging

    rig, cfg = _load_run(args.run)
    bind = _read_character(args.image, args.run, cfg, rig).bind
    w = metrics.learned_weights(rig, bind)[0]
    character = rigging.Rig.from_weights(bind[0], w)
    angles = rigging.wave_motion(character.skeleton.P, args.frames, amplitude=args.amplitude)
    frames = character.render(angles)
    if args.dissected:
        layers = character.render_dissected(angles)  # (k, m, C, H, W)
        frames = torch.cat([frames, layers.sum(1)], -1)
    path = rigging.write_animation(frames, args.out, fps=args.fps, scale=args.scale)
    print(f"wrote {path}: {args.frames} frames, {character.skeleton.P} joints read off the weights")
    return 0


def _cmd_export(args) -> int:
    from . import export, images, runs

    out = Path(args.out)
    try:
        export.check_format(out)
        if args.fps <= 0:
            raise export.ExportError(f"--fps must be positive, got {args.fps}")
        ex = export.build(args.run, args.image, animation=args.animation, fps=args.fps, detail=args.mesh_detail)
        written = export.write(ex, out)
    except (export.ExportError, images.ImageError, FileNotFoundError, runs.TrainingError) as e:
        raise UserError(str(e)) from e
    print(f"wrote {', '.join(map(str, written))}: {len(ex.vertices)} vertices, {len(ex.triangles)} triangles, {ex.m} bones, "
          f"{len(ex.angles)} frames at {ex.fps:g} fps")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(args.out, minutes=args.minutes, held_out=args.held_out, seed=args.seed, fresh=args.fresh,
             quiet=args.quiet, recipe=args.recipe, max_steps=args.max_steps, poses=args.poses)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .characters import PAINTS, POSES

    ap = argparse.ArgumentParser(prog="deeprig-lite", description="Unsupervised 2D attachment weights (Deep Rigging).")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("make-dataset", help="write a dataset file (.npz)")
    kinds = p.add_subparsers(dest="kind", required=True)
    a = kinds.add_parser("a", help="Dataset A: procedural 15-bone characters with ground truth (Algorithm 1)")
    a.add_argument("--out", required=True, help="output .npz file")
    a.add_argument("--samples", type=int, default=500, help="number of samples (default 500, as the thesis)")
    a.add_argument("--size", type=int, default=64, help="image side S in pixels (default 64)")
    a.add_argument("--n", type=int, default=4, help="target poses per sample (default 4)")
    a.add_argument("--alpha", type=float, default=35.0, help="pose range in degrees (default 35)")
    a.add_argument("--coupling", type=float, default=0.0, help="0 = independent joints, 1 = distal joints rigid with parents")
    a.add_argument("--shift", type=float, default=0.05, help="root translation range as a fraction of S (default 0.05)")
    a.add_argument("--background", default="none", choices=["none", "solid", "noise", "image"])
    a.add_argument("--background-image", help="image file for --background image")
    a.add_argument("--paint", default="parts", choices=list(PAINTS),
                   help="how characters are painted (the ground truth is the same): one colour per part (the thesis), garments "
                        "shared by parts, patterns across parts, one colour, or a mix")
    a.add_argument("--poses", default="alpha", choices=list(POSES),
                   help="target poses: the alpha-range sampler, or DeepMimic motion capture (pip install pybullet)")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--force", action="store_true", help="overwrite an existing file made with other parameters")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    a.set_defaults(func=_cmd_make_dataset)
    b = kinds.add_parser("b", help="Dataset B: frames of real footage, keyed, cropped, sampled by Algorithm 2")
    b.add_argument("--video", help="video file (mp4/avi/mov/gif)")
    b.add_argument("--frames", help="folder of numbered images (RGBA frames: use --method alpha)")
    b.add_argument("--batches", help="JSON or CSV of frame batches (neutral_frame, prefix, suffix, num_samples)")
    b.add_argument("--batch", type=int, nargs=4, metavar=("NEUTRAL", "PREFIX", "SUFFIX", "SAMPLES"), help="one batch on the command line")
    b.add_argument("--out", required=True)
    b.add_argument("--size", type=int, default=64)
    b.add_argument("--n", type=int, default=4)
    b.add_argument("--method", default="chroma", choices=["chroma", "median", "alpha"],
                   help="green-screen key, background subtraction (static camera), or the frames' own alpha")
    b.add_argument("--background-model", default="motion", choices=["motion", "median"],
                   help="--method median: plate from the frames where motion says the subject is away (default), or the plain median")
    b.add_argument("--key-colour", type=int, nargs=3, default=[0, 177, 64], metavar=("R", "G", "B"))
    b.add_argument("--components", type=int, default=1, help="keep the N largest connected components")
    b.add_argument("--margin", type=float, default=0.08)
    b.add_argument("--max-frames", type=int)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_cmd_make_dataset)

    from .recipes import DEFAULT_RECIPE, RECIPES

    t = sub.add_parser("train", help="train Network A and Network B")
    t.add_argument("--data", help="dataset .npz (Dataset A or B)")
    t.add_argument("--stream", action="store_true", help="fresh Dataset A characters every batch instead of a file")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--m", "--channels", dest="m", type=int, default=15,
                   help="weight channels / joints (default 15; --channels under torchrun, which reads --m as its own)")
    t.add_argument("--recipe", default=DEFAULT_RECIPE, choices=sorted(RECIPES), help=f"training recipe (default {DEFAULT_RECIPE})")
    t.add_argument("--max-minutes", type=float, help="stop cleanly after this many minutes in all (a resumed run counts its earlier time)")
    t.add_argument("--max-steps", type=int, help="stop cleanly after this many steps")
    t.add_argument("--epochs", type=int, default=500)
    t.add_argument("--steps-per-epoch", type=int, help="streaming: steps per epoch (default 50)")
    t.add_argument("--size", type=int, default=64, help="streaming: image side (default 64)")
    t.add_argument("--n", "--targets", dest="n", type=int, default=4,
                   help="streaming: targets per sample (default 4; --targets under torchrun)")
    t.add_argument("--alpha", type=float, help="streaming: pose range in degrees")
    t.add_argument("--coupling", type=float, help="streaming: coupling in [0, 1]")
    t.add_argument("--paint", choices=list(PAINTS), help="streaming: how the characters are painted (default parts)")
    t.add_argument("--poses", choices=list(POSES), help="streaming: target poses, alpha (default) or mocap (pip install pybullet)")
    t.add_argument("--lr", type=float)
    t.add_argument("--batch-size", type=int)
    t.add_argument("--regularizer", choices=["none", "thesis", "identity", "equivariance"])
    t.add_argument("--mask", action="store_true", help="Network A with a mask head (§3.3.2)")
    t.add_argument("--start", metavar="RUN", help="with --data: start from the rig of this run (a stream's of the same m, e.g. "
                                                 "deeprig-lite demo's runs/demo/run): its Network A is kept through training while "
                                                 "Network B learns the character's motion. Better on characters like the stream's, "
                                                 "worse on real footage (README, 'Your own character')")
    t.add_argument("--lock-b-epochs", type=int, default=0, help="staggered training: freeze Network B for h epochs")
    t.add_argument("--lock-mask-epochs", type=int, default=0, help="staggered training: freeze the mask head for k epochs")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--resume", action="store_true",
                   help="continue the run in --out (killed, stopped or finished) to the budget given now; with the same budget a "
                        "finished run is kept as it is")
    t.add_argument("--processes", type=int, help="training processes on this machine, each with its share of the cores and of "
                                                 "a step's samples (DistributedDataParallel; default: 2 for one character's "
                                                 "file on a CPU of 2 or more cores, else 1)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train)

    w = sub.add_parser("weights", help="attachment weights of a trained run")
    w.add_argument("--run", required=True)
    w.add_argument("--data", help="dataset .npz: one row of weights per sample's bind image")
    w.add_argument("--image", help="one character's picture, any size (PNG/WebP/TIFF/JPEG; alpha or a plain background): weights "
                                   "in the picture's frame, and a colourised PNG beside them")
    w.add_argument("--out", required=True, help="output .npz with array `weights`: (N, m, S, S) for --data, (1, m, H, W) for --image")
    w.set_defaults(func=_cmd_weights)

    e = sub.add_parser("evaluate", help="metrics of a trained run on a dataset file with ground truth")
    e.add_argument("--run", required=True)
    e.add_argument("--data", required=True)
    e.add_argument("--out", required=True, help="metrics .json")
    e.add_argument("--limit", type=int, default=64, help="evaluate the first N samples (default 64; 0 = all)")
    e.add_argument("--poses", type=int, default=10, help="novel poses for the rig error (default 10)")
    e.set_defaults(func=_cmd_evaluate)

    an = sub.add_parser("animate", help="rig an image from its generated weights and animate it")
    an.add_argument("--run", required=True)
    an.add_argument("--image", required=True)
    an.add_argument("--out", required=True, help=".gif or .mp4")
    an.add_argument("--frames", type=int, default=24)
    an.add_argument("--fps", type=int, default=12)
    an.add_argument("--amplitude", type=float, default=0.35, help="joint swing in radians")
    an.add_argument("--scale", type=int, default=3, help="pixel upscaling of the frames")
    an.add_argument("--dissected", action="store_true", help="also draw each channel's layer (Appendix A-4)")
    an.set_defaults(func=_cmd_animate)

    x = sub.add_parser("export", help="a character's rig as glTF 2.0 or Spine 4.x JSON")
    x.add_argument("--run", required=True)
    x.add_argument("--image", required=True, help="the character's picture (as weights --image reads it)")
    x.add_argument("--out", required=True, help="FILE.glb, FILE.gltf (texture embedded) or FILE.json (Spine; .atlas and .png beside it)")
    x.add_argument("--animation", default="demo", help="demo (each joint's swing) or a poses JSON file: {\"degrees\": [[m angles], ...]}")
    x.add_argument("--fps", type=float, default=24.0)
    x.add_argument("--mesh-detail", type=float, help="mesh spacing in the picture's pixels (default: its longer side / 24)")
    x.set_defaults(func=_cmd_export)

    d = sub.add_parser("demo", help="train, evaluate on held-out characters, write figures + animation")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--minutes", type=float, default=10.0, help="training time (default 10)")
    d.add_argument("--max-steps", type=int, help="also stop after this many steps")
    d.add_argument("--held-out", type=int, default=16, help="held-out characters to evaluate on")
    d.add_argument("--poses", type=int, default=10, help="novel poses for the rig error")
    d.add_argument("--recipe", choices=sorted(RECIPES), help=f"training recipe (default {DEFAULT_RECIPE})")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--fresh", action="store_true", help="delete an earlier demo in --out and start clean")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=_cmd_demo)
    p = sub.add_parser("notebook", help="execute a teaching notebook and keep its figures")
    p.add_argument("name", help="notebook number or name, e.g. 01")
    p.add_argument("--out", help="folder for the executed notebook and figures (default runs/notebooks/NAME)")
    p.add_argument("--smoke", action="store_true", help="reduced sizes (as CI runs it)")
    p.set_defaults(func=_cmd_notebook)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"deeprig-lite: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("deeprig-lite: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
