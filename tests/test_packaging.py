"""The wheel, as a user installs it: built from a copy of the checkout, installed into a fresh
virtual environment, and its `fdir` run from an empty folder, where no checkout file is in
reach. The environment shares one build across the module, and the user's numba cache: the
kernels are cached by the digest of their sources, not by where they are installed, so the
wheel loads the kernels its checkout compiled (and compiles them once if they are not there)."""

from __future__ import annotations

import json
import re
import os
import shutil
import site
import subprocess
import sys
import time
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# folder -> the package's folder in the wheel, as pyproject.toml maps them
PACKAGE_DIRS = {folder: package.replace(".", "/") for package, folder in tomllib.loads(
    (ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].items()}
# hidden entries include .git and a .venv the README suggests creating in the checkout
IGNORED = shutil.ignore_patterns(".*", "venv", "build", "dist", "*.egg-info", "__pycache__",
                                 "*.mcap")


class Installed:
    def __init__(self, wheel: Path, venv_dir: Path, home: Path):
        self.wheel, self.home = wheel, home
        self.bin = venv_dir / "bin"
        self.env = {**os.environ, "TMPDIR": str(home / "tmp"), "PYTHONNOUSERSITE": "1"}
        self.env.pop("PYTHONPATH", None)
        (home / "tmp").mkdir()
        self.cwd = home / "empty"
        self.cwd.mkdir()

    def run(self, *args, timeout):
        return subprocess.run([*args], cwd=self.cwd, env=self.env, capture_output=True,
                              text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    home = tmp_path_factory.mktemp("wheel")
    source = home / "source"
    shutil.copytree(ROOT, source, ignore=IGNORED)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "-q", "-w", str(home / "dist"), str(source)],
                           capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    (wheel,) = (home / "dist").glob("fdir-*.whl")
    venv_dir = home / "venv"
    venv.create(venv_dir, system_site_packages=True, with_pip=True)
    # the dependencies are those of the interpreter running the tests, which may itself be a
    # virtual environment; its folders go after the new one's own site-packages, and as plain
    # paths, so that the editable install of the checkout it may hold is never activated
    purelib = Path(subprocess.run([str(venv_dir / "bin" / "python"), "-c",
                                   "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    (purelib / "outer_environment.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    pip = subprocess.run([str(venv_dir / "bin" / "python"), "-m", "pip", "install", "-q",
                          "--no-deps", "--no-index", str(wheel)],
                         capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr
    return Installed(wheel, venv_dir, home)


def test_the_wheel_holds_every_file_of_the_packages_and_the_licence(installed):
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    for folder, package in PACKAGE_DIRS.items():
        for path in (ROOT / folder).rglob("*"):
            inside = path.relative_to(ROOT / folder)
            if path.is_file() and "__pycache__" not in inside.parts:
                assert f"{package}/{inside.as_posix()}" in names, f"{folder}/{inside} not in the wheel"
    assert any(n.endswith(".dist-info/LICENSE") or "/licenses/LICENSE" in n for n in names)
    metadata = zipfile.ZipFile(installed.wheel).read(
        next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "Apache-2.0" in metadata


def test_the_wheel_is_what_the_new_environment_imports(installed):
    done = installed.run(str(installed.bin / "python"), "-c",
                         "import fdir, fdir.scenarios; print(fdir.__file__); "
                         "print(list(fdir.scenarios.__path__)[0])", timeout=60)
    assert done.returncode == 0, done.stderr
    package, scenarios = (Path(line) for line in done.stdout.split())
    venv_dir = installed.bin.parent
    assert package.is_relative_to(venv_dir) and scenarios.is_relative_to(venv_dir)


def test_simulate_runs_from_an_empty_folder(installed):
    started = time.monotonic()
    done = installed.run(str(installed.bin / "fdir"), "simulate", "--scenario", "nominal",
                         "--duration-s", "20", "--quiet", timeout=600)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["steps"] == 20
    print(f"simulate in the fresh install: {time.monotonic() - started:.0f} s")


def test_demo_runs_from_an_empty_folder_with_its_default_scenario(installed):
    started = time.monotonic()
    summary = installed.home / "demo.json"
    done = installed.run(str(installed.bin / "fdir"), "demo", "--orbits", "0.01",
                         "--summary-json", str(summary), "--quiet", timeout=900)
    assert done.returncode == 0, done.stderr
    figures = json.loads(summary.read_text())
    assert figures["samples"] > 0
    assert figures["attitude_error_deg"]["without_fdir"]["mean"] is not None
    assert list(installed.cwd.iterdir()) == []
    print(f"demo in the fresh install: {time.monotonic() - started:.0f} s")


DOCUMENTS = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
WRITES = re.compile(r"--(?:out|plot|record|summary-json|workdir|db)[ =](\S+)")


def test_code_and_docs_cite_nothing_outside_the_repository():
    cited = []
    for path in [*DOCUMENTS, *ROOT.glob("*/*.py")]:
        if path.parent.name == "tests":
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"ERRATA|ARCHITECTURE\.md|\.\./shared|/work/", line):
                cited.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert cited == []


def test_every_relative_link_of_the_docs_names_a_file_of_the_repository():
    broken = []
    for path in DOCUMENTS:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text()):
            if "://" not in target and not (path.parent / target).exists():
                broken.append(f"{path.relative_to(ROOT)} -> {target}")
    assert broken == []


def test_the_readme_opens_with_the_two_commands_and_its_examples_write_outside_the_repository():
    text = (ROOT / "README.md").read_text()
    quickstart = text.split("## Quickstart", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    assert quickstart.splitlines() == ['pip install -e . && fdir demo',
                                       'pip install -e ".[test]" && python -m pytest -q']
    assert re.findall(r"^## (.+)$", text, re.M)[0] == "Quickstart"
    commands = [line for block in re.findall(r"```sh\n(.*?)```", text, re.S)
                for line in block.splitlines() if line.startswith("fdir ")]
    targets = [t for line in commands for t in WRITES.findall(line)]
    assert targets and all(t.startswith("/tmp/fdir-scratch/") for t in targets), targets


def test_a_scenario_is_found_by_name_and_a_file_of_that_name_wins(tmp_path, monkeypatch):
    from fdir.simulator import scenario

    examples = sorted(p.stem for p in (ROOT / "examples" / "scenarios").glob("*.toml"))
    assert scenario.shipped() == examples
    monkeypatch.chdir(tmp_path)
    by_name = scenario.load("sun_reflection")
    assert [a.kind for a in by_name.anomalies] == ["sun_reflection"]
    assert scenario.load("sun_reflection.toml").anomalies == by_name.anomalies
    (tmp_path / "sun_reflection.toml").write_text('[satellite]\nid = "local-file"\n')
    assert scenario.load("sun_reflection.toml").satellite_id == "local-file"
    with pytest.raises(scenario.ScenarioError, match="no shipped scenario of that name "
                                                     r"\(shipped: bias, .*sun_reflection\)"):
        scenario.load("sun_reflexion")


def test_an_unknown_scenario_name_is_one_line_and_exit_2(tmp_path):
    done = subprocess.run([sys.executable, "-m", "fdir.service.cli", "simulate", "--scenario",
                           "sun_reflexion", "--quiet"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    shipped = ", ".join(sorted(p.stem for p in (ROOT / "examples" / "scenarios").glob("*.toml")))
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "fdir simulate: cannot read scenario sun_reflexion: no such file, and no shipped "
        f"scenario of that name (shipped: {shipped})"]
