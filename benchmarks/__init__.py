"""The benchmark scripts, run from the repository root as ``python -m benchmarks.<script>``
(``python -m benchmarks.perf --help``); shared helpers in :mod:`benchmarks.common`."""
