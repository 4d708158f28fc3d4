"""The README's API examples, run as written (only the port differs) against the real service."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.launch import ServiceProcess

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "readme-token"


def _api_block() -> str:
    text = (ROOT / "README.md").read_text()
    api = text[text.index("## The API") :]
    return re.search(r"```bash\n(.*?)```", api, re.S).group(1)


@pytest.mark.skipif(shutil.which("curl") is None, reason="the README's examples use curl")
def test_the_readme_api_examples_run_verbatim(default_bundle, tmp_path):
    block = _api_block()
    assert "calidet simulate" in block and "/v1/detect" in block and "/v1/recalibrate" in block
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "calidet").write_text(f'#!/bin/sh\nexec {sys.executable} -m calidet "$@"\n')
    (bindir / "calidet").chmod(0o755)
    with ServiceProcess(default_bundle, tmp_path / "state", token=TOKEN) as svc:
        script = block.replace("http://127.0.0.1:8000", svc.url)
        # every curl also prints its status code on a line of its own
        prelude = 'curl() { command curl -w "\\nHTTP %{http_code}\\n" "$@"; }\n'
        env = {
            **os.environ,
            "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}",
            "PYTHONPATH": str(ROOT),
            "CALIDET_ADMIN_TOKEN": TOKEN,
        }
        run = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", prelude + script],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert run.returncode == 0, run.stderr[-2000:]
    codes = re.findall(r"^HTTP (\d+)$", run.stdout, re.M)
    assert codes == ["200"] * block.count("curl -s"), run.stdout[-3000:]
    assert '"version":1' in run.stdout.replace(" ", "")  # the recalibration stored version 1


def test_every_setting_is_documented():
    from service.settings import Settings

    text = (ROOT / "README.md").read_text()
    missing = [
        f"CALIDET_{name.upper()}" for name in Settings.model_fields if f"`CALIDET_{name.upper()}`" not in text
    ]
    assert missing == []
    assert all(f.description for f in Settings.model_fields.values())


def test_every_cli_flag_has_help():
    import argparse

    from calidet.cli import build_parser

    missing = []

    def walk(prefix: str, parser: argparse.ArgumentParser) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(f"{prefix} {name}", sub)
            elif action.dest != "help" and not action.help:
                missing.append(f"{prefix} {'/'.join(action.option_strings) or action.dest}")

    walk("calidet", build_parser())
    assert missing == []
