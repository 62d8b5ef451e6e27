"""Device resolution and per-stage timing shared by every stage of the pipeline."""

from __future__ import annotations

import statistics
import time
from contextlib import contextmanager

import warp as wp

wp.config.quiet = True
# Module-compile messages would drown the tables the CLI and benchmarks print.
if wp.config.log_level == wp.LOG_INFO:
    wp.config.log_level = wp.LOG_WARNING


def resolve_device(device=None) -> wp.context.Device:
    """Return a Warp device, or raise ``ValueError`` naming the parameter and what is allowed."""
    try:
        return wp.get_device(device)
    except Exception as exc:  # Warp raises ValueError or RuntimeError depending on the case
        found = [f"'{d.alias}' ({'the CPU' if d.is_cpu else d.name})" for d in wp.get_devices()]
        if len(found) == 1 and not wp.get_cuda_device_count():
            there = f"this machine has only {found[0]}: Warp finds no CUDA GPU here"
        else:
            there = f"this machine has {', '.join(found) or 'no Warp device'}"
        raise ValueError(f"device={device!r} is not available; {there}") from exc


class StageTimer:
    """Records the time of named pipeline stages.

    On CUDA the time comes from events recorded on the device's stream, so it is GPU time and not
    launch overhead; on the CPU it is wall clock (launches there are synchronous). ``kind`` says
    which, so a table never mixes the two silently.
    """

    def __init__(self, device, enabled: bool = True):
        self.device = resolve_device(device)
        self.enabled = enabled
        self.kind = "cuda-events" if self.device.is_cuda else "cpu-wall"
        self._pending: list[tuple[str, object, object]] = []
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        if not self.enabled:
            yield
            return
        if self.device.is_cuda:
            start = wp.Event(self.device, enable_timing=True)
            end = wp.Event(self.device, enable_timing=True)
            wp.record_event(start)
            yield
            wp.record_event(end)
            self._pending.append((name, start, end))
        else:
            t0 = time.perf_counter()
            yield
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1e3

    def resolve(self) -> dict[str, float]:
        """Synchronise pending CUDA events and return {stage: ms}."""
        for name, start, end in self._pending:
            wp.synchronize_event(end)
            self.ms[name] = self.ms.get(name, 0.0) + wp.get_event_elapsed_time(start, end)
        self._pending.clear()
        return dict(self.ms)


def time_gpu(fn, device=None, warmup: int = 3, repeats: int = 20) -> dict:
    """Median time of ``fn()`` over ``repeats`` runs after ``warmup`` runs.

    CUDA events on CUDA devices, wall clock on the CPU; the result says which.
    """
    dev = resolve_device(device)
    for _ in range(warmup):
        fn()
    wp.synchronize_device(dev)
    samples = []
    for _ in range(repeats):
        if dev.is_cuda:
            start = wp.Event(dev, enable_timing=True)
            end = wp.Event(dev, enable_timing=True)
            wp.record_event(start)
            fn()
            wp.record_event(end)
            wp.synchronize_event(end)
            samples.append(wp.get_event_elapsed_time(start, end))
        else:
            t0 = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t0) * 1e3)
    return {
        "median_ms": statistics.median(samples),
        "min_ms": min(samples),
        "repeats": repeats,
        "clock": "cuda-events" if dev.is_cuda else "cpu-wall",
        "device": dev.name if dev.is_cuda else "cpu",
    }


def init_warp() -> None:
    """Initialise Warp, keeping its native "no CUDA driver" notice off stderr.

    On a machine without an NVIDIA driver Warp's native library prints that notice straight to
    file descriptor 2; the CLI promises one line of stderr per error, so the notice is filtered
    out and anything else Warp prints during initialisation is passed on.
    """
    import os
    import sys
    import tempfile

    if getattr(wp._src.context, "runtime", None) is not None:
        return  # already initialised (Warp has no public query for this)
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        capture.seek(0)
        lines = capture.read().decode(errors="replace").splitlines()
    for line in lines:
        if "Could not find or load the NVIDIA CUDA driver" not in line:
            print(line, file=sys.stderr)


# Bytes a rendered pixel takes at most, the device buffers of every stage together (G-buffer,
# sort keys, raw, blurred and composited AO, the reference's float64 sums) with room for their
# host copies: a frame is refused before anything is allocated when it cannot fit.
FRAME_BYTES_PER_PIXEL = 256


def check_frame_memory(width: int, height: int, device=None, what: str = "the image") -> None:
    """Raise ``ValueError`` naming the size when a ``width`` x ``height`` frame's buffers would not
    fit in the free memory of ``device`` (checked before they are allocated, so an impossible
    size is one clear error instead of a failed allocation midway)."""
    dev = resolve_device(device)
    need = int(width) * int(height) * FRAME_BYTES_PER_PIXEL
    try:
        free = int(dev.free_memory)
    except Exception:  # a device that cannot say: the allocation itself will tell
        return
    if free > 0 and need > free:
        raise ValueError(f"{what} of {width}x{height} pixels needs about {need / 2**30:.3g} GiB on {dev.alias}, "
                         f"which has {free / 2**30:.3g} GiB free; choose a smaller width and height")
