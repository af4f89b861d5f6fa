#!/usr/bin/env python3
"""Checks that the server's modules depend on each other one way only.

Every top-level module of `server/src` has a layer (below); a module may use only modules of lower
layers, never one of its own layer or above, so there is no import cycle. The crate root (`lib.rs`)
wires the layers together and may use any of them; nothing below it may use what the root itself
defines (`crate::SOME_ITEM` is an arrow up to the top), so items live in the module that owns them.
Each `crate::…` and `super::…` path in a module's files counts, in `use` items (grouped ones
included) and inline in code. docs/DESIGN.md's table of layers must say the same as LAYERS.

    python3 tools/layers.py           # prints the module graph; exits 1 on a wrong-way edge
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

# Outermost first. A module may use the modules of the layers after its own.
LAYERS: list[list[str]] = [
    ["grpc", "http"],  # transports: translate, never decide
    ["telemetry"],  # logging set-up and the request span
    ["config"],  # the command line, turned into each part's own options
    ["service"],  # admission, the request pipeline and its metrics lifecycle
    ["memory"],  # host memory: the budget's default, the resident set, the peak model (keyed like the cost model)
    ["render", "error", "budget"],  # results -> bytes and summaries; the one error table; the cost model
    ["depth"],  # mode pipelines: input preparation, plane plans, heads
    ["engine"],  # bundle, ONNX Runtime sessions, the batched stages
    ["batch"],  # dynamic batching policy and stage workers
    ["codec", "net"],  # bytes <-> pixels; accepting connections under a limit
    ["metrics"],  # Prometheus registry: a leaf
]

ROOT = Path(__file__).resolve().parent.parent / "server" / "src"


def layer_of(module: str) -> int:
    for i, names in enumerate(LAYERS):
        if module in names:
            return i
    raise SystemExit(f"tools/layers.py: module {module!r} has no layer; add it to LAYERS")


def strip_comments(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r"//[^\n]*", "", text)


def top_level_paths(group: str) -> list[str]:
    """First path segments of a `{a::b, c, d::{e, f}}` group's members."""
    out, depth, cur = [], 0, ""
    for ch in group:
        if ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        if depth == 0:
            cur += ch
    out.append(cur)
    return [p.strip().split("::")[0].strip() for p in out if p.strip()]


def references(text: str, module_path: list[str]) -> set[str]:
    """Top-level modules a file of module `module_path` (e.g. ["grpc", "stream"]) refers to."""
    text = strip_comments(text)
    refs: set[str] = set()
    for m in re.finditer(r"\bcrate::\{", text):
        start = m.end()
        depth, i = 1, start
        while depth and i < len(text):
            depth += {"{": 1, "}": -1}.get(text[i], 0)
            i += 1
        refs.update(top_level_paths(text[start : i - 1]))
    refs.update(re.findall(r"\bcrate::([A-Za-z_][A-Za-z0-9_]*)\b", text))
    for m in re.finditer(r"\b((?:super::)+)([a-z_][a-z0-9_]*)\b", text):
        up = m.group(1).count("super::")
        parent = module_path[:-up] if up <= len(module_path) else []
        refs.add(parent[0] if parent else m.group(2))
    refs.discard("self")
    return refs


def design_table_mismatches() -> list[str]:
    """Where docs/DESIGN.md's table of layers (`| N | `a`, `b` | ... |`) differs from LAYERS."""
    design = ROOT.parent.parent / "docs" / "DESIGN.md"
    table: dict[int, set[str]] = {}
    for m in re.finditer(r"^\| (\d+) \| ((?:`[a-z_]+`(?:, )?)+) \|", design.read_text(), re.M):
        table[int(m.group(1))] = set(re.findall(r"`([a-z_]+)`", m.group(2)))
    want = {i: set(names) for i, names in enumerate(LAYERS)}
    if table == want:
        return []
    return [f"docs/DESIGN.md's layer table says {sorted(table.get(i, set()))} at layer {i}, tools/layers.py {sorted(want.get(i, set()))}"
            for i in sorted(set(table) | set(want)) if table.get(i) != want.get(i)]


def main() -> int:
    modules: dict[str, set[str]] = {}
    for path in sorted(ROOT.rglob("*.rs")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in ("bin",) or rel.name in ("main.rs", "lib.rs"):
            continue  # binaries and the crate root use the crate's public API
        own = rel.parts[0].removesuffix(".rs")
        module_path = [part.removesuffix(".rs") for part in rel.parts if part != "mod.rs"]
        refs = references(path.read_text(), module_path)
        modules.setdefault(own, set()).update(r for r in refs if r != own)
    known = {n for layer in LAYERS for n in layer}
    bad = []
    for mod, refs in sorted(modules.items()):
        for r in sorted(refs - known):
            if (ROOT / f"{r}.rs").exists() or (ROOT / r / "mod.rs").exists():
                continue  # a module without a layer: reported below
            bad.append(f"{mod} uses crate::{r}, an item of the crate root (move it into the module that owns it)")
    bad.extend(design_table_mismatches())
    print("module      layer  uses")
    for mod in sorted(modules, key=lambda m: (layer_of(m), m)):
        uses = sorted(r for r in modules[mod] if r in known)
        print(f"{mod:<11} {layer_of(mod):>5}  {', '.join(uses) or '-'}")
        for r in uses:
            if layer_of(r) <= layer_of(mod):
                bad.append(f"{mod} (layer {layer_of(mod)}) uses {r} (layer {layer_of(r)})")
    missing = sorted(set(modules) - known)
    for m in missing:
        bad.append(f"{m} has no layer")
    if bad:
        print("\nwrong-way dependencies (a module may only use modules of later layers):")
        for b in bad:
            print("  " + b)
        return 1
    print("\nok: every dependency points to a lower layer, so there is no cycle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
