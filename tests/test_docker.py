"""The image cannot be built here: check that docker/ agrees with pyproject.toml and the Makefile."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
MAKEFILE = (ROOT / "Makefile").read_text()


def _instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    out, cur = [], ""
    for line in text.splitlines():
        if not cur and (not line.strip() or line.lstrip().startswith("#")):
            continue
        cur += line.rstrip("\\").rstrip() + " " if line.rstrip().endswith("\\") else line
        if not line.rstrip().endswith("\\"):
            word, _, rest = cur.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
            cur = ""
    return out


INSTR = _instructions(DOCKERFILE)


def test_torch_pin_is_the_same_in_dockerfile_pyproject_and_makefile() -> None:
    arg = next(v for k, v in INSTR if k == "ARG" and v.startswith("TORCH_VERSION="))
    docker = arg.split("=", 1)[1]
    pins = [d for d in PYPROJECT["project"]["dependencies"] if d.startswith("torch")]
    assert pins == [f"torch=={docker}"]
    make = set(re.findall(r"torch==([0-9][0-9.]*)", MAKEFILE))
    assert make == {docker}
    # PyPI's Linux torch is the CUDA build: the Makefile searches the CPU index too
    torch_line = next(ln for ln in MAKEFILE.splitlines() if "install" in ln and "torch==" in ln)
    assert "--extra-index-url $(TORCH_INDEX)" in torch_line
    assert re.search(r"^TORCH_INDEX \?= https://download\.pytorch\.org/whl/cpu$", MAKEFILE, re.M)
    # torch comes from the CPU index in its own step, before the other dependencies
    torch_step = next(i for i, (k, v) in enumerate(INSTR) if k == "RUN" and "torch==${TORCH_VERSION}" in v)
    assert "download.pytorch.org/whl/cpu" in INSTR[torch_step][1]
    deps_step = next(i for i, (k, v) in enumerate(INSTR) if k == "RUN" and "requirements.txt" in v)
    assert torch_step < deps_step


def test_python_of_the_image_meets_requires_python() -> None:
    image = next(v for k, v in INSTR if k == "ARG" and v.startswith("PYTHON_IMAGE="))
    m = re.search(r"python:(\d+)\.(\d+)", image)
    assert m, image
    ver = (int(m.group(1)), int(m.group(2)))
    spec = PYPROJECT["project"]["requires-python"]
    lo = tuple(int(x) for x in re.search(r">=(\d+)\.(\d+)", spec).groups())
    hi = tuple(int(x) for x in re.search(r"<(\d+)\.(\d+)", spec).groups())
    assert lo <= ver < hi
    # SUMO_HOME points into that Python's site-packages
    assert f"python{ver[0]}.{ver[1]}/site-packages/sumo" in DOCKERFILE


def _requirements(extras: str) -> list[str]:
    run = next(v for k, v in INSTR if k == "RUN" and "requirements.txt" in v)
    code = re.search(r'python -c "(.*?)" +> /tmp/requirements.txt', run).group(1)
    env = {**os.environ, "CHARSIM_EXTRAS": extras}
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env=env, check=True)
    return res.stdout.splitlines()


def test_dependency_step_installs_exactly_pyprojects_dependencies() -> None:
    deps = PYPROJECT["project"]["dependencies"]
    assert _requirements("") == deps
    assert _requirements("ray") == deps + PYPROJECT["project"]["optional-dependencies"]["ray"]
    for name in ("fastapi", "uvicorn", "websockets", "orjson", "urllib3"):  # the service's own
        assert any(d.startswith(name) for d in deps), name


def test_every_package_directory_is_copied_and_installed() -> None:
    copies = [v.split()[0].rstrip("/") for k, v in INSTR if k == "COPY" and "--from" not in v]
    roots = {p.split(".")[0] if p == "charsim" or p.startswith("charsim.") else p
             for p in PYPROJECT["tool"]["setuptools"]["packages"]}
    dirs = set(PYPROJECT["tool"]["setuptools"]["package-dir"].values())
    assert {"charsim"} == roots
    for d in dirs:
        assert d in copies, f"{d}/ is a package directory but the Dockerfile does not COPY it"
    assert any(k == "RUN" and "pip install --no-deps ." in v for k, v in INSTR)
    # the web view's files are package data under charsim/ (copied with it)
    data = PYPROJECT["tool"]["setuptools"]["package-data"]["charsim.service.static"]
    for pattern in data:
        assert list((ROOT / "charsim" / "service" / "static").glob(pattern)), pattern


def test_default_command_is_the_service_with_a_healthcheck() -> None:
    entry = json.loads(next(v for k, v in INSTR if k == "ENTRYPOINT"))
    cmd = json.loads(next(v for k, v in INSTR if k == "CMD"))
    assert entry == ["charsim"] and cmd[:3] == ["serve", "--host", "0.0.0.0"]
    port = cmd[cmd.index("--port") + 1]
    assert f"EXPOSE {port}" in DOCKERFILE.replace("EXPOSE  ", "EXPOSE ")
    assert "--token" not in cmd  # the token comes from the environment (CHARSIM_TOKEN)
    hc = next(v for k, v in INSTR if k == "HEALTHCHECK")
    assert f"127.0.0.1:{port}/v1/health" in hc and "CHARSIM_TOKEN" in hc


def test_compose_runs_the_service_on_a_ray_head() -> None:
    comp = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]
    svc, head = comp["charsim"], comp["ray-head"]
    cmd = svc["command"]
    assert cmd[:3] == ["serve", "--host", "0.0.0.0"]
    assert cmd[cmd.index("--backend") + 1] == "ray"
    # not a Ray node itself: a Ray Client of the head (a GCS address needs a local raylet)
    assert cmd[cmd.index("--address") + 1].startswith("ray://ray-head:")
    assert "CHARSIM_TOKEN" in svc["environment"]
    assert svc["build"]["args"]["CHARSIM_EXTRAS"] in PYPROJECT["project"]["optional-dependencies"]
    assert head["image"] == svc["image"]  # Ray needs the same Python and packages on both
    # a tag of its own: the plain `docker build -t charsim` image has no Ray in it, and
    # `compose up` would take an existing charsim:latest for the Ray head as it is
    assert svc["image"] != "charsim:latest" and svc["image"].startswith("charsim:")
    assert head["entrypoint"] == ["ray"] and "--head" in head["command"]
    port = cmd[cmd.index("--address") + 1].rsplit(":", 1)[1]
    assert head["command"][head["command"].index("--ray-client-server-port") + 1] == port
    assert any(d.startswith("ray[client]") for d in PYPROJECT["project"]["optional-dependencies"]["ray"])
