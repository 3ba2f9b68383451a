"""A built wheel installs and runs from any directory: the config ships inside the package."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_wheel_runs_from_another_directory(tmp_path):
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist")],
                   check=True, capture_output=True, timeout=300)
    wheel = next((tmp_path / "dist").glob("dosrl-*.whl"))
    # the license travels with it (PEP 639: the SPDX expression and the file itself)
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        metadata = zf.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
        licence_files = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
        assert licence_files, names
        assert "BSD 3-Clause License" in zf.read(licence_files[0]).decode()
    assert "License-Expression: BSD-3-Clause" in metadata.splitlines(), metadata[:2000]
    assert "License-File: LICENSE" in metadata.splitlines()
    assert "Requires-Dist: control>=0.10" in metadata.splitlines()  # a runtime dependency, imported lazily
    site = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--no-index", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}

    def run(*args, cmd=(sys.executable, "-m", "dosrl")):
        return subprocess.run([*cmd, *args], cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)

    where = run("-c", "import dosrl, dosrl.config; print(dosrl.__file__); print(dosrl.config.conf_dir())",
                cmd=(sys.executable,))
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(site)) for line in where.stdout.split()), where.stdout  # the wheel, not the checkout
    proc = run("game.N=20", f"hydra.run.dir={elsewhere}/run")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((elsewhere / "run" / "summary.json").read_text())
    assert summary["N"] == 20 and abs(summary["nash_conv"]) < 1e-8
    proc = run(f"checkpoint={summary['checkpoint']}", "eval.T=20000", f"hydra.run.dir={elsewhere}/eval",
               cmd=(sys.executable, "-m", "dosrl.evaluate"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (elsewhere / "eval" / "eval.json").is_file()
    # the console script, with a help that names the program and describes the keys
    proc = run("--help", cmd=(str(site / "bin" / "dosrl"),))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("dosrl:") and "__main__" not in proc.stdout
    for words in ("== Config groups", "solver=adp", "game.lam_a", "solver.time_limit"):
        assert words in proc.stdout
