"""The set-up files agree with each other, and the package's configuration behaves as documented."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parent.parent


def _names(reqs):
    return {re.split(r"[<>=!~\[ ]", r.strip(), maxsplit=1)[0].lower() for r in reqs if r.strip() and not r.strip().startswith("-")}


def test_environment_yml_names_the_same_packages_as_pyproject():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    py = _names(meta["dependencies"])
    for extra in meta["optional-dependencies"].values():
        py |= _names(extra)
    env = (ROOT / "environment.yml").read_text()
    pip_section = env.split("- pip:", 1)[1]
    conda = _names(line.strip()[2:] for line in pip_section.splitlines() if line.strip().startswith("- "))
    assert py == conda, f"only in pyproject: {py - conda}, only in environment.yml: {conda - py}"


def test_only_py_notebooks_are_committed_and_paired():
    pairing = (ROOT / "notebooks" / "jupytext.toml").read_text()
    assert "ipynb,py:percent" in pairing
    assert "notebooks/*.ipynb" in (ROOT / ".gitignore").read_text()
    for nb in (ROOT / "notebooks").glob("[0-9]*.py"):
        text = nb.read_text()
        assert "# %%" in text and "SMOKE" in text, f"{nb.name} must be py:percent and read SMOKE"


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "bash tests/run.sh" in readme and "bash tests/run.sh" in ci
    assert "torch==2.13.0" in readme and "torch==2.13.0" in ci


def _run(code, **env):
    import os

    e = {k: v for k, v in os.environ.items() if k not in ("DEEPRIG_SMOKE", "DEEPRIG_THREADS", "OMP_WAIT_POLICY")}
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, cwd=ROOT)


def test_smoke_switch_and_thread_policy_are_read_once_from_the_environment():
    code = "import deeprig_lite, os, torch; from deeprig_lite import config; print(config.SMOKE, torch.get_num_threads(), os.environ['OMP_WAIT_POLICY'])"
    out = _run(code, DEEPRIG_SMOKE="1", DEEPRIG_THREADS="1")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "1", "PASSIVE"]
    out = _run(code, DEEPRIG_THREADS="2")
    assert out.stdout.split() == ["False", "2", "PASSIVE"]


def test_bad_thread_count_is_a_clear_error():
    out = _run("import deeprig_lite", DEEPRIG_THREADS="0")
    assert out.returncode != 0 and "DEEPRIG_THREADS must be a positive integer" in out.stderr


def test_cli_help_and_unknown_notebook():
    out = subprocess.run([sys.executable, "-m", "deeprig_lite", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "notebook" in out.stdout
    out = subprocess.run([sys.executable, "-m", "deeprig_lite", "notebook", "99"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "no notebook matching '99'" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize("mod", ["config", "transforms", "skeleton", "skinning", "examples", "viz", "cli", "images", "runs", "export"])
def test_every_module_opens_with_a_docstring(mod):
    import importlib

    m = importlib.import_module(f"deeprig_lite.{mod}")
    assert m.__doc__ and len(m.__doc__.strip()) > 20


def test_scripts_and_notebooks_import_deeprig_lite_before_torch():
    """OMP_WAIT_POLICY only takes effect if deeprig_lite (config) is imported before torch."""
    import re

    for f in [*ROOT.glob("benchmarks/*.py"), *ROOT.glob("notebooks/[0-9]*.py"), *ROOT.glob("data_scripts/*.py")]:
        lines = f.read_text().splitlines()
        torch_at = [i for i, line in enumerate(lines) if re.match(r"^(import torch|from torch)", line)]
        ours_at = [i for i, line in enumerate(lines) if re.match(r"^(import deeprig_lite|from deeprig_lite)", line)]
        if torch_at:
            assert ours_at and ours_at[0] < torch_at[0], f"{f.name}: import deeprig_lite before torch"


def test_train_takes_channels_and_targets_for_torchrun():
    # torchrun reads --m / --n as abbreviations of its own options; the long names pass through it
    from deeprig_lite import cli

    p = cli.build_parser()
    a = p.parse_args(["train", "--stream", "--out", "r", "--channels", "5", "--targets", "2"])
    b = p.parse_args(["train", "--stream", "--out", "r", "--m", "7", "--n", "3"])
    assert (a.m, a.n, b.m, b.n) == (5, 2, 7, 3)
