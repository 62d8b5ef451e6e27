"""The lean kernels as the GPU runs them: compiled ahead of time for sm_90 (an H100; no GPU is
needed) and disassembled (benchmarks/sass_loops.py). Their measured speed rests on a step loop
that keeps its values in registers at every register cap the library picks
(hbao_warp.ao.lean.plan_registers): a spill there would reload local memory on every sample. The
direction loop around it may spill (that is what a cap trades for more resident warps).
"""

import json
from pathlib import Path

import pytest

from benchmarks import sass_loops
from hbao_warp.ao import lean

# Image sizes on each side of every band of lean.SIZE_REGISTERS, so that each cap it can pick is here.
SHAPES = [(600, 800), (720, 1280), (1080, 1920), (1440, 2560), (2160, 3840), (4320, 7680)]


def used_plans() -> list:
    """Every (fast math, layout, register cap) the library launches at for SHAPES."""
    plans = set()
    for fast in (True, False):
        for layout in lean.LAYOUTS:
            if (fast, layout) not in lean.DEFAULTS:
                continue  # no such kernel: the exact full-layout kernel is the generated one
            for shape in SHAPES:
                cap = lean.plan_registers(fast, layout, shape)
                plans.add((fast, layout, lean.DEFAULTS[(fast, layout)] if cap == "auto" else cap))
    return sorted(plans, key=lambda plan: (not plan[0], plan[1], -1 if plan[2] is None else plan[2]))


PLANS = used_plans()


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory):
    sass_loops.find_tools()
    return tmp_path_factory.mktemp("sass")


def test_the_plans_include_every_size_band():
    caps = {(fast, layout): {cap for f, l, cap in PLANS if (f, l) == (fast, layout)} for fast, layout, _ in PLANS}
    assert caps[(True, "deinterleaved")] >= {64, 48, 40}
    assert caps[(True, "full")] >= {None, 56}


@pytest.mark.parametrize("fast, layout, cap", PLANS,
                         ids=[f"{'fast' if f else 'ieee'}-{l}-{c}" for f, l, c in PLANS])
def test_step_loops_do_not_spill_at_the_caps_in_use(fast, layout, cap, build_dir):
    kernel = lean.lean_kernel(layout, fast, False, cap)
    sass, usage = sass_loops.kernel_sass(kernel, 90, build_dir)
    if cap is not None:
        assert usage["registers"] <= cap
    found = [loop for loop in sass_loops.loops(sass) if loop[1] > 8]
    assert len(found) >= 2, "no step loop inside a direction loop"
    direction_loop = max(found, key=lambda loop: loop[1])
    for start, count, ops in found:
        if (start, count) == direction_loop[:2]:
            continue
        assert sass_loops.local_traffic(ops) == {"LDL": 0, "STL": 0}, (f"loop at {start:#x}", count, usage)


def generated_caps_in_use() -> list:
    """(estimator, cap) for every cap tuning.GENERATED_REGISTERS gives a built-in at SHAPES."""
    from hbao_warp.ao.kernels import generated_registers
    from hbao_warp.ao.tuning import GENERATED_REGISTERS

    return sorted({(name, generated_registers(name, shape)) for name in GENERATED_REGISTERS for shape in SHAPES}
                  - {(name, None) for name in GENERATED_REGISTERS}, key=str)


@pytest.mark.parametrize("name, cap", generated_caps_in_use(), ids=lambda v: str(v))
def test_generated_kernels_step_loops_do_not_spill_at_their_caps(name, cap, build_dir):
    """A generated kernel's register cap (tuning.GENERATED_REGISTERS) keeps its innermost loop, the
    per-sample work, in registers: the cap is held, and that loop neither reloads nor saves."""
    from hbao_warp.ao import make_kernel
    from hbao_warp.ao.estimators import BUILTIN

    sass, usage = sass_loops.kernel_sass(make_kernel(BUILTIN[name], max_registers=cap), 90, build_dir)
    assert usage["registers"] <= cap
    found = [loop for loop in sass_loops.loops(sass) if loop[1] > 8]
    assert found, "no loop found"
    assert sass_loops.local_traffic(found[0][2]) == {"LDL": 0, "STL": 0}, (found[0][:2], usage)


BEFORE = json.loads((Path(__file__).parent / "data" / "sass_before_kernel_family.json").read_text())["kernels"]


@pytest.mark.parametrize("name", ["horizon", "split", "gtao", "bitmask", "ssao_so", "bitmask_layers"])
def test_generated_kernels_step_loops_are_no_heavier_than_the_hand_written(name, build_dir):
    """Every kernel make_kernel generates for a built-in estimator, against the hand-written
    kernel it replaced (tests/data/sass_before_kernel_family.json): its innermost loop, the
    per-sample work, has no more local-memory traffic (spills, and registers saved around the
    division subroutines) and at most 8 % more instructions. The layered bitmask, new, is held to
    the bitmask's."""
    from hbao_warp.ao import make_kernel
    from hbao_warp.ao.estimators import BUILTIN

    before = BEFORE["bitmask" if name == "bitmask_layers" else name]
    sass, usage = sass_loops.kernel_sass(make_kernel(BUILTIN[name]), 90, build_dir)
    found = [loop for loop in sass_loops.loops(sass) if loop[1] > 8]
    assert found, "no loop found"
    start, count, ops = found[0]
    local = sass_loops.local_traffic(ops)
    assert local["LDL"] <= before["innermost_local"]["LDL"] and local["STL"] <= before["innermost_local"]["STL"], \
        (f"loop at {start:#x}", count, local, usage)
    if name != "bitmask_layers":
        assert count <= 1.08 * before["innermost_loop"], (count, before)
