"""The `deeprig-lite` command line (also `python -m deeprig_lite`).

Subcommands so far:
  make-dataset a  write a Dataset A file (procedural characters with ground truth)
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
                                         shift=args.shift, background=args.background)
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
    raise UserError(f"unknown dataset kind {args.kind!r}")


def build_parser() -> argparse.ArgumentParser:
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
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--force", action="store_true", help="overwrite an existing file made with other parameters")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    a.set_defaults(func=_cmd_make_dataset)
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
