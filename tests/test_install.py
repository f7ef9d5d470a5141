"""The C export from a regular install: build the wheel, install it into a fresh venv (outside the
checkout, so nothing is imported from the source tree), run the README's export command from a
temporary folder, ``make`` it and run the built benchmark; then the same for a user's spec file.

The venv reuses the running environment's installed dependencies: a ``.pth`` file in its
site-packages lists the running interpreter's site directories (its venv's or the system's, and the
user site of a ``pip install --user``), which Python appends to ``sys.path`` after the venv's own
site-packages, so the wheel's copy of the project comes first; the ``.pth`` files in those
directories are not processed, so an editable install of the checkout stays invisible.  The wheel
is built with pip's build isolation (setuptools from the package index or pip's cache).  About
40 s, most of it Numba compiling the robot's kernels in the new site-packages."""
import json
import os
import re
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(shutil.which("make") is None or shutil.which(os.environ.get("CC", "gcc")) is None,
                                reason="needs make and a C compiler")


def readme_export_command() -> str:
    """The export command line of the README (the `python -m codegen.c_export ... && make -C OUT` line)."""
    lines = [ln.strip() for ln in (ROOT / "README.md").read_text().splitlines()
             if re.match(r"\s+python -m codegen\.c_export .*&& make -C OUT$", ln)]
    assert len(lines) == 1, "README: expected one indented `python -m codegen.c_export ... && make -C OUT` line"
    return lines[0]


def running_site_dirs() -> list[str]:
    """The site directories of the running interpreter (where its packages are installed), without
    the checkout: its (venv's or system) site-packages, then the user site when it is enabled."""
    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    return [d for d in dict.fromkeys(dirs) if Path(d).is_dir() and Path(d).resolve() != ROOT]


def _run(cmd, cwd, env, timeout=600):
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                         shell=isinstance(cmd, str))
    assert out.returncode == 0, f"{cmd}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out.stdout


def test_wheel_install_exports_builds_and_runs(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for pkg in ("rti_qih", "codegen"):  # a copy: the build's build/ and egg-info stay out of the checkout
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RTI_QIH_CACHE_DIR")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(tmp_path / "dist")], tmp_path, env)
    wheel = next((tmp_path / "dist").glob("rti_qih-*.whl"))
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path, env)
    python = venv / "bin" / "python"
    venv_site = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], tmp_path, env).strip()
    (Path(venv_site) / "running_environment.pth").write_text("\n".join(running_site_dirs()) + "\n")
    # --force-reinstall: where the project is already installed (CI's editable install), pip would
    # otherwise keep that one; the venv gets its own copy, the outside one is left alone
    _run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--force-reinstall", str(wheel)], tmp_path, env)
    work = tmp_path / "work"
    work.mkdir()
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"  # `python` of the README command is the venv's
    env["RTI_QIH_CACHE_DIR"] = str(tmp_path / "cache")
    where = _run(["python", "-c", "import rti_qih, codegen; print(rti_qih.__file__); print(codegen.__file__)"], work, env)
    assert all(Path(p).is_relative_to(venv) for p in where.split()), where
    _run(readme_export_command(), work, env)
    bench = json.loads(_run([str(work / "OUT" / "rti_bench"), "20"], work, env).splitlines()[0])
    assert bench["steps"] == 20 and set(bench["status"]) == {1}
    spec = work / "leaky_spec.py"  # a user's own model, exported from its own folder
    spec.write_text("import sympy as sp\nfrom codegen.spec import ModelSpec\n\n\ndef spec():\n"
                    "    x, u = sp.symbols('x1 u1', real=True)\n"
                    "    return ModelSpec(name='leaky', description='unstable scalar', states=[x], inputs=[u],\n"
                    "                     params={}, rhs=[x + u], input_bounds=([-1.0], [1.0]))\n")
    _run("python -m codegen.c_export --model leaky_spec.py --controller B --x0 0.3 LEAKY && make -C LEAKY", work, env)
    run = json.loads(_run([str(work / "LEAKY" / "rti_bench"), "30"], work, env).splitlines()[0])
    assert set(run["status"]) == {1} and abs(run["final_state"][0]) < 0.01
    assert any((tmp_path / "cache").glob("leaky-*/leaky_kernels.py"))
