"""The README's "Your own model" walkthrough, run exactly as printed in a temporary folder.

Each fenced block after a ``<!-- walkthrough: KIND -->`` marker is taken verbatim: ``file NAME``
blocks are written to NAME, consecutive ``python`` blocks run as one session (the walkthrough
continues its variables), ``shell`` blocks run in bash, all in the README's order.  The blocks'
``python`` and ``rti-qih`` are the running interpreter (``sys.executable``, also when a venv's
interpreter is called by its path without the venv on PATH) and the console script installed next
to it, through two wrapper scripts first on PATH."""
import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
MARKED = re.compile(r"<!-- walkthrough: (file \S+|python|shell) -->\n```\w*\n(.*?)```", re.S)


def console_script(name: str) -> Path:
    """The console script ``name`` of the running interpreter's installation: next to
    sys.executable (a venv, a system install) or in the scripts folder of its install scheme (the
    user scheme of ``pip install --user``)."""
    import sysconfig

    folders = [Path(sys.executable).parent, Path(sysconfig.get_path("scripts"))]
    if sys.platform != "win32":
        folders.append(Path(sysconfig.get_path("scripts", f"{os.name}_user")))
    for folder in folders:
        if (folder / name).is_file():
            return folder / name
    raise AssertionError(f"console script {name!r} not found in {[str(f) for f in folders]}; install the project "
                         f"(pip install -e .) with this interpreter, {sys.executable}")


def commands_of_this_interpreter(folder: Path) -> Path:
    """folder/bin holding `python` (exec sys.executable) and `rti-qih` (exec its console script)."""
    bin_dir = folder / "bin"
    bin_dir.mkdir(parents=True)
    for name, target in (("python", Path(sys.executable)), ("rti-qih", console_script("rti-qih"))):
        wrapper = bin_dir / name
        wrapper.write_text(f'#!/bin/sh\nexec "{target}" "$@"\n')
        wrapper.chmod(wrapper.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return bin_dir


def walkthrough() -> list[tuple[str, str]]:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### Your own model"):]
    section = section[:section.index("\n## ")]
    return MARKED.findall(section)


def test_walkthrough_has_every_step():
    kinds = [k.split()[0] for k, _ in walkthrough()]
    assert kinds == ["file", "file", "shell", "python", "python", "shell", "shell"]


@pytest.mark.skipif(shutil.which("make") is None or shutil.which("gcc") is None, reason="needs make and gcc")
def test_walkthrough_runs_as_printed(tmp_path):
    tools = commands_of_this_interpreter(tmp_path / "tools")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RTI_QIH_CACHE_DIR": str(tmp_path / "cache"),
           "PATH": f"{tools}{os.pathsep}{os.environ.get('PATH', '')}"}
    outputs, session = [], []

    def run(cmd):
        out = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, f"{cmd}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
        outputs.append(out.stdout)

    for kind, body in walkthrough():
        if kind.startswith("file"):
            (tmp_path / kind.split()[1]).write_text(body)
        elif kind == "python":
            session.append(body)
        else:
            if session:
                run([sys.executable, "-c", "\n".join(session)])
                session = []
            run(["bash", "-c", f"set -e\n{body}"])
    python_out, bench_out = outputs[1], outputs[2]
    printed = re.search(r"It prints `(alpha = [^`]+)` and `(cost [^`]+)`", (ROOT / "README.md").read_text())
    assert printed and python_out.splitlines() == [printed.group(1), printed.group(2)]
    # the problem file's closed loop from the command line is the Python session's closed loop
    cli = json.loads((tmp_path / "run.json").read_text())
    assert set(cli["qp_status_counts"]) == {"solved"} and cli["max_input_violation"] == 0.0
    assert f"cost {cli['cost']:.4f}" == printed.group(2).split(",")[0]
    run_c = json.loads(bench_out.splitlines()[-1])
    assert set(run_c["status"]) == {1} and np.linalg.norm(run_c["final_state"]) < 0.02
    assert (tmp_path / "pendulum_cli" / "librti.a").is_file()
    assert list((tmp_path / "cache").glob("pendulum-*/pendulum_kernels.py"))
