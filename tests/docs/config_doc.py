"""docs/configuration.md's block of `bi3d-server --help`: `python3 tests/docs/config_doc.py --write`
rewrites it from the release binary (`make docs-config`); the docs test checks it and the flags table."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "configuration.md"
BEGIN, END = "<!-- bi3d-server --help: begin -->", "<!-- bi3d-server --help: end -->"


def server_help() -> str:
    """The binary's own --help, without this shell's BI3D_* values (clap prints them)."""
    binary = ROOT / "target" / "release" / "bi3d-server"
    env = {k: v for k, v in os.environ.items() if not k.startswith("BI3D_") and k != "COLUMNS"}
    out = subprocess.run([str(binary), "--help"], capture_output=True, text=True, env=env, check=True).stdout
    return "\n".join(line.rstrip() for line in out.strip().splitlines())


def block(text: str) -> str:
    return "```text\n" + text + "\n```"


def documented(doc: str) -> tuple[str, str]:
    """(the doc before the block, the block's text)."""
    head, rest = doc.split(BEGIN, 1)
    return head, rest.split(END, 1)[0].strip()


def flags(help_text: str) -> list[str]:
    return [f for f in re.findall(r"^\s+(?:-\w, )?(--[a-z0-9-]+)", help_text, re.M) if f not in ("--help", "--version")]


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: config_doc.py --write")
    doc = DOC.read_text()
    head, _ = documented(doc)
    tail = doc.split(END, 1)[1]
    DOC.write_text(head + BEGIN + "\n" + block(server_help()) + "\n" + END + tail)
    print(f"wrote {DOC.relative_to(ROOT)}")
