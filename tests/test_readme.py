"""The README's command-line section runs as written: in a fresh shell, after the README's set-up
(``make demo``: the environment and ``demo-out/``), every command of the block exits 0."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from deftransfer.io import load_correspondence, read_mesh

ROOT = Path(__file__).resolve().parents[1]


def _command_block() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Command line\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```sh\n(.*?)```", section, re.S)
    assert blocks, "the README's command-line section has no sh block"
    return blocks[0]


def test_the_block_sets_up_with_activate_and_the_demo_data():
    block = _command_block()
    lines = [ln.split("#")[0].strip() for ln in block.splitlines() if ln.strip()]
    assert lines[0] == ". .venv/bin/activate" and lines[1] == "cd demo-out/data"
    assert all(ln.startswith("deftransfer ") for ln in lines[2:]) and len(lines) > 3


@pytest.mark.slow
def test_readme_commands_run_as_written_after_the_demo(tmp_path):
    venv = Path(sys.prefix)
    if not (venv / "bin" / "activate").is_file():
        pytest.skip("not running in a virtual environment (the README's set-up makes one)")
    (tmp_path / ".venv").symlink_to(venv)
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", str(tmp_path)), "LANG": "C.UTF-8"}
    for k in ("DEFTRANSFER_CACHE_DIR", "XDG_CACHE_HOME", "TMPDIR"):
        if k in os.environ:
            env[k] = os.environ[k]
    setup = subprocess.run(
        ["bash", "-c", ". .venv/bin/activate && deftransfer demo -o demo-out -q"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert setup.returncode == 0, setup.stderr
    run = subprocess.run(
        ["bash", "-e", "-c", _command_block()],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    d = tmp_path / "demo-out" / "data"
    corr = load_correspondence(d / "horse_camel.npz")
    assert len(list((d / "camels").glob("*.obj"))) == 10
    Y, F = read_mesh(d / "camels" / "horse-01.obj")
    assert Y.shape == corr.V_tgt.shape and (F == corr.F_tgt).all()
    assert (d / "camel-gallop.npz").is_file() and (d / "camels-auto" / "horse-01.obj").is_file()
