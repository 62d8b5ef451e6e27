"""SASS of the AO kernels without a GPU: registers per thread and the instruction mix of each loop.

    python -m benchmarks.sass_loops [--arch 90] [--kernels lean|passes|all] [--dump DIR] [--caps none,48,40]

Run from the repository root. Warp compiles each kernel to a cubin for ``--arch`` ahead of time
(NVRTC, no driver needed), ``cuobjdump -sass`` disassembles it, and every backward branch's body
(a loop) is listed, innermost first, with its instruction count and opcode histogram; a kernel's
step loop is the first one, and the largest loop (a kernel's direction loop) last, each with its
local-memory loads and stores (LDL / STL: spilled registers reloaded and saved). ``--caps``
compiles the lean kernels at those register caps in place of their defaults and uncapped;
``--kernels all`` adds every kernel :func:`hbao_warp.ao.make_kernel` generates for the built-in
estimators, and their floors. Counting a loop's instructions before and after a change says what
the change costs per sample before any GPU time is spent. Needs ``cuobjdump`` and ``nvdisasm``:
on PATH, or installed with pip (``pip install nvidia-cuda-cuobjdump nvidia-cuda-nvdisasm``, in the
test extras), whose ``bin`` folder is then found. tests/test_sass.py checks with it that the lean
kernels' step loops do not spill at the register caps the library uses.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import warp as wp

from benchmarks.common import parse_caps

INSTRUCTION = re.compile(r"\s*/\*([0-9a-f]{4,})\*/\s+(.*?);")


def kernels(which: str, caps=None) -> dict:
    """``{label: kernel}``: the lean kernels (``caps`` None: at their default and uncapped register
    caps; else at each cap), and for ``passes`` / ``all`` the half-resolution and deinterleave
    passes, for ``all`` the generated exact kernels and floors as well."""
    from hbao_warp.ao import deinterleave, lean

    settings = [("auto", ""), (None, ", uncapped")] if caps is None else \
        [(cap, ", uncapped" if cap is None else f", cap {cap}") for cap in caps]
    found = {}
    if which in ("lean", "all"):
        for fast in (True, False):
            precision = "fast" if fast else "IEEE"
            for regs, label in settings:
                for layout in lean.LAYOUTS:
                    if (fast, layout) in lean.DEFAULTS:
                        found[f"lean {layout} ({precision}{label})"] = lean.lean_kernel(layout, fast, False, regs)
    if which == "all":
        from hbao_warp.ao import make_kernel
        from hbao_warp.ao.estimators import BUILTIN

        for name, estimator in BUILTIN.items():
            found[f"exact {name}"] = make_kernel(estimator)
            if estimator.march == "screen":
                found[f"exact {name} floor"] = make_kernel(estimator, floor=True)
    if which in ("all", "passes"):
        from hbao_warp.ao import upsample

        down, up, up_words, down_pairs = upsample.fast_math_kernels()
        found.update({"downsample (fast)": down, "downsample pairs (fast)": down_pairs,
                      "upsample per pixel (fast)": up, "upsample words (fast)": up_words,
                      "deinterleave words": deinterleave.deinterleave_words_kernel})
    return found


def find_tools() -> None:
    """Put the pip-installed ``cuobjdump`` and ``nvdisasm`` (``nvidia/cu*/bin``) on PATH where
    they are not on it already; SystemExit naming the packages where there are none."""
    if all(shutil.which(tool) for tool in ("cuobjdump", "nvdisasm")):
        return
    try:
        import nvidia

        folders = [str(b) for root in nvidia.__path__ for b in sorted(Path(root).glob("cu*/bin"))]
    except ImportError:
        folders = []
    os.environ["PATH"] = os.pathsep.join([*folders, os.environ.get("PATH", "")])
    for tool in ("cuobjdump", "nvdisasm"):
        if shutil.which(tool) is None:
            sys.exit(f"{tool} not found: pip install nvidia-cuda-cuobjdump nvidia-cuda-nvdisasm (or put it on PATH)")


def kernel_sass(kernel, arch: int, build: Path) -> tuple[str, dict]:
    """The SASS of ``kernel``'s forward function compiled for ``arch`` (no GPU needed), and its
    resource usage: ``{"registers", "stack", "local"}`` per thread (bytes for the last two;
    STACK holds the call frames of the IEEE division and square-root subroutines and any spilled
    registers, LOCAL local arrays)."""
    cubin = wp.compile_aot_module(kernel.module, arch=arch, module_dir=build, use_ptx=False)[0]
    sass = subprocess.run(["cuobjdump", "-sass", str(cubin)], capture_output=True, text=True, check=True).stdout
    usage = subprocess.run(["cuobjdump", "--dump-resource-usage", str(cubin)], capture_output=True, text=True,
                           check=True).stdout
    # A module may hold several kernels: keep this one's forward function, in both listings.
    sass = function_text(sass, kernel.key, r"Function : ")
    usage = function_text(usage, kernel.key, r" Function ")
    found = {name: re.findall(rf"{tag}:(\d+)", usage) for name, tag in
             (("registers", "REG"), ("stack", "STACK"), ("local", "LOCAL"))}
    return sass, {name: int(v[0]) if v else None for name, v in found.items()}


def local_traffic(ops: collections.Counter) -> dict:
    """``{"LDL": n, "STL": n}``: the local-memory loads and stores (spills) among ``ops``."""
    return {kind: sum(n for op, n in ops.items() if op.startswith(kind)) for kind in ("LDL", "STL")}


def function_text(listing: str, key: str, marker: str) -> str:
    """The part of a cuobjdump listing that belongs to the forward function of kernel ``key``
    (Warp names it ``<key>_<hash>_cuda_kernel_forward``); the whole listing if none matches."""
    parts = listing.split(marker)
    for part in parts[1:]:
        name = part.split(None, 1)[0] if part.strip() else ""
        if name.startswith(key + "_") and "cuda_kernel_forward" in name:
            return marker + part
    return listing


def loops(sass: str) -> list[tuple[int, int, collections.Counter]]:
    """(start address, instruction count, opcode counts) of each backward branch's body, smallest first."""
    ins = [(int(m.group(1), 16), m.group(2).strip()) for m in map(INSTRUCTION.match, sass.splitlines()) if m]
    index = {addr: k for k, (addr, _) in enumerate(ins)}
    found = []
    for k, (addr, text) in enumerate(ins):
        target = re.search(r"\bBRA\b.*?0x([0-9a-f]+)", text)
        if target and int(target.group(1), 16) < addr and int(target.group(1), 16) in index:
            body = ins[index[int(target.group(1), 16)]:k + 1]
            if not body:
                continue
            ops = collections.Counter(re.sub(r"^@!?U?P\w+\s+", "", t).split()[0] for _, t in body)
            found.append((body[0][0], len(body), ops))
    return sorted(found, key=lambda item: item[1])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100 / H200)")
    p.add_argument("--kernels", choices=("lean", "passes", "all"), default="lean",
                   help="lean: the lean AO kernels; passes: the half-resolution and deinterleave passes; all: both, "
                        "and the generated exact kernels and their floors")
    p.add_argument("--dump", type=Path, default=None, help="also write each kernel's SASS here")
    p.add_argument("--loops", type=int, default=2, help="loops listed per kernel (innermost first)")
    p.add_argument("--caps", type=parse_caps, default=None, help="lean kernels at these register caps, e.g. none,48,40")
    args = p.parse_args()
    # Before hbao_warp makes its modules (they take the options when created): no adjoint code to compile.
    wp.config.enable_backward = False
    wp.config.quiet = True
    find_tools()
    build = Path(tempfile.mkdtemp(prefix="hbao-sass-"))
    for name, kernel in kernels(args.kernels, args.caps).items():
        sass, usage = kernel_sass(kernel, args.arch, build)
        count = sum(1 for line in sass.splitlines() if INSTRUCTION.match(line))
        loads = sum(1 for line in sass.splitlines() if INSTRUCTION.match(line) and "LDG" in line)
        print(f"== {name}: {usage['registers']} registers, {usage['stack']} bytes stack, "
              f"{usage['local']} bytes local per thread; {count} instructions, {loads} global loads")
        if args.dump:
            args.dump.mkdir(parents=True, exist_ok=True)
            (args.dump / (re.sub(r"\W+", "_", name).strip("_") + ".sass")).write_text(sass)
        # Loops of a few instructions are the index arithmetic's correction steps
        # (hbao_warp.ao.lean.small_divide), which seldom run: left out, so the step loop is listed first.
        found = [loop for loop in loops(sass) if loop[1] > 8]
        listed = found[: args.loops] + ([found[-1]] if len(found) > args.loops else [])
        for start, count, ops in listed:
            top = ", ".join(f"{op} {n}" for op, n in ops.most_common(12))
            local = local_traffic(ops)
            print(f"   loop at {start:#06x}: {count} instructions (all paths), LDL {local['LDL']} STL {local['STL']}: {top}")


if __name__ == "__main__":
    main()
