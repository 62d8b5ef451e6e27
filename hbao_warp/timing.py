"""GPU timing for your own measurements, the same the sweeps and benchmarks use: ``time_gpu(fn)``
times a callable with CUDA events after warm-up (the wall clock on the CPU, labelled as such) and
returns the median of many runs; ``StageTimer`` times the stages of a frame."""

from ._device import StageTimer, time_gpu

__all__ = ["StageTimer", "time_gpu"]
