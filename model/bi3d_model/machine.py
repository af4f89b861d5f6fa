"""What the GPU burst needs of the machine it lands on, checked in seconds before anything heavy runs.

The GPU machine is lent for minutes, cannot install anything, and runs the package from the working
tree with its own python3; a missing module found after the checkpoint has loaded and the workers have
started costs a large share of that time. So `python -m bi3d_model burst` asks this module first, which
imports nothing but the standard library until it knows the rest is there, and fails with the whole
list of what is missing rather than the first ImportError.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

# import name -> what provides it (the GPU image's pip names)
BURST_MODULES = {
    "numpy": "numpy",
    "PIL": "pillow",
    "skimage": "scikit-image (its sample images are textures of the synthetic scenes)",
    "torch": "torch (with CUDA for --device cuda)",
}
# only to start from a bundle's weights (`--from-bundle`)
BUNDLE_MODULES = {"onnx": "onnx"}


def cpu_count() -> int:
    """CPUs this process may run on (a container's share, not the host's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def cpu_has_bf16(cpuinfo: str | None = None) -> bool:
    """Whether the CPU does bf16 arithmetic in hardware (AMX or AVX512-BF16), from /proc/cpuinfo."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return False
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def missing_modules(modules: dict[str, str]) -> list[str]:
    return [f"python module {name!r} ({what})" for name, what in modules.items()
            if importlib.util.find_spec(name) is None]


def missing_textures() -> list[str]:
    """scikit-image sample images the generator's texture list names but this install lacks: without
    them the generator silently draws from a smaller pool, i.e. other scenes than here."""
    import skimage

    root = Path(skimage.__file__).parent / "data"
    return [f"scikit-image sample image {n} (in {root})" for n in _texture_names() if not (root / n).exists()]


def cuda_problems() -> list[str]:
    import torch

    if not torch.cuda.is_available():
        return [f"CUDA: torch {torch.__version__} sees no GPU (torch.cuda.is_available() is False)"]
    if not torch.cuda.is_bf16_supported():
        return [f"CUDA: {torch.cuda.get_device_name(0)} has no bf16 (the burst trains under bf16 autocast)"]
    return []


def burst_problems(device: str, from_bundle: bool = False) -> list[str]:
    """Everything the burst would trip over on this machine, one line each (empty: ready). `device` is
    "cuda" or "cpu" (the dry run)."""
    problems = missing_modules(BURST_MODULES)
    if from_bundle:
        problems += missing_modules(BUNDLE_MODULES)
    if problems:
        return problems  # the checks below import these modules
    if len(missing_textures()) == len(_texture_names()):
        problems.append("scikit-image's sample images: none of those the scenes use is installed")
    if device == "cuda":
        problems += cuda_problems()
    return problems


def burst_warnings() -> list[str]:
    """What makes the burst's scenes differ from here without stopping it: some sample images missing
    (the generator draws from the others; the burst logs a scene fingerprint, and the way back scores
    on scenes made here)."""
    return missing_textures()


def _texture_names() -> tuple[str, ...]:
    from .synth import _SKIMAGE_TEXTURES

    return _SKIMAGE_TEXTURES


def describe(device: str) -> dict[str, object]:
    """The machine in a few facts, for the burst's log (only after `burst_problems` came back empty)."""
    import numpy
    import PIL
    import skimage
    import torch

    facts: dict[str, object] = {
        "cpus": cpu_count(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "pillow": PIL.__version__,
        "scikit-image": skimage.__version__,
    }
    if device == "cuda":
        props = torch.cuda.get_device_properties(0)
        facts.update({"gpu": props.name, "gpu_memory_gib": round(props.total_memory / 2**30, 1),
                      "cuda": torch.version.cuda, "multiprocessors": props.multi_processor_count})
    return facts
