"""Architecture lines: maths modules never import SUMO; SUMO_HOME is found by itself."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SUMO_FREE = ["charsim.character", "charsim.rewards", "charsim.spaces", "charsim.config",
             "charsim.types", "charsim.seeding", "charsim.io", "charsim.controllers",
             "charsim.observer", "charsim.schema", "charsim.records", "charsim.iin",
             "charsim.iin.train", "charsim.iin.infer", "charsim.iin.live", "charsim.estimators"]


def _run(code: str, env: dict[str, str] | None = None) -> str:
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return res.stdout.strip()


def test_maths_modules_do_not_import_sumo() -> None:
    code = ("import sys\n" + "".join(f"import {m}\n" for m in SUMO_FREE)
            + "print(sorted(m for m in ('libsumo', 'traci', 'sumolib') if m in sys.modules))")
    assert _run(code) == "[]"


def test_sumo_home_is_derived_from_the_installed_wheel() -> None:
    env = {k: v for k, v in os.environ.items() if k != "SUMO_HOME"}
    out = _run("from charsim.sumo_paths import sumo_home, sumo_binary; import os;"
               "print(sumo_home()); print(sumo_binary('sumo')); print(os.environ['SUMO_HOME'])", env)
    home, binary, exported = out.splitlines()
    assert Path(binary).is_file() and Path(binary).parent == Path(home) / "bin"
    assert exported == home


def test_data_only_sumo_home_set_by_libsumo_is_not_trusted(tmp_path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "SUMO_HOME"}
    env["SUMO_HOME"] = str(tmp_path)  # like libsumo's import does: a home without bin/
    out = _run("from charsim.sumo_paths import sumo_binary; print(sumo_binary('netconvert'))", env)
    assert Path(out).is_file()
