"""The package as pip builds it: metadata ranges, every subpackage in the wheel, the entry point runs.

The full install from nothing (`pip install torch==2.13.0` then `pip install .` into a fresh
venv, minutes of downloads) is `make install-check`; this test builds the wheel and installs
it, without its dependencies, into a venv that borrows this one's installed packages.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_has_every_package_and_states_ranges(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("percopt-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith("METADATA"))).decode()
    src = {str(p.relative_to(ROOT)) for p in (ROOT / "percopt_cli").rglob("*.py") if "__pycache__" not in p.parts}
    assert src <= names, f"missing from the wheel: {sorted(src - names)}"
    requires = [ln.split(":", 1)[1].strip() for ln in meta.splitlines() if ln.startswith("Requires-Dist:")]
    torch = [r for r in requires if r.startswith("torch")]
    assert torch == ["torch>=2.4"], torch  # a range: percopt installs beside the user's torch
    numba = [r for r in requires if r.startswith("numba")]
    assert numba == ["numba>=0.60"], numba  # a range open to current releases: public API only (issue 31)
    assert not [r for r in requires if r.startswith("llvmlite")]  # nothing of ours uses llvmlite: numba brings it
    dask = [r for r in requires if r.startswith("dask")]
    assert dask and all('extra == "dask"' in r for r in dask), dask  # an extra, not a hard dependency

    import site

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    # The dependencies come from this environment's site-packages, listed after the venv's own
    # (a path in a .pth file is added as it is: the editable install's own .pth is not run).
    (own,) = (venv / "lib").glob("python3*/site-packages")
    (own / "borrowed.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    # the wheel goes into the new venv's own site-packages, ahead of this checkout
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    code = "import percopt_cli, percopt_cli.control.bounds.theorem as t; print(percopt_cli.__file__)"
    r = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and str(venv) in r.stdout, r.stdout + r.stderr
    r = subprocess.run([str(venv / "bin" / "percopt"), "--version"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "percopt 0.1.0", r.stdout + r.stderr
    # the configs, the layout template, py.typed and the license travel in the wheel: a pip user's copy works
    for name in ("percopt_cli/configs/paper.yaml", "percopt_cli/configs/schema.json", "percopt_cli/py.typed",
                 "percopt_cli/configs/sweeps/noise.yaml", "percopt_cli/io/foxglove_layout.json"):
        assert name in names, name
    assert any(n.endswith("licenses/LICENSE") for n in names) and "License-Expression: MIT" in meta
    assert any(r.startswith("psutil") for r in requires) and any(r.startswith("gymnasium") for r in requires)
    code = ("import percopt_cli as pc; cfg = pc.load_config('paper'); from percopt_cli.core.shipped import config_dir; "
            "print(cfg.name, config_dir())")
    r = subprocess.run([str(py), "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.split()[0] == "paper" and str(venv) in r.stdout, r.stdout + r.stderr
    r = subprocess.run([str(venv / "bin" / "percopt"), "config", "init", "certified", str(tmp_path / "mine")],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "mine" / "certified.yaml").read_text() == (ROOT / "configs" / "certified.yaml").read_text()
