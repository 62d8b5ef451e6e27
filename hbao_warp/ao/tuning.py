"""Every tuning constant of the AO kernels' launches in one table: register caps, block sizes and
the image sizes where a launch shape changes. None of them changes an image, only how fast it is
made. They were chosen by timing them on a GPU; docs/performance.md gives the measurements.

A register cap trades resident warps (which hide the loads' latency) against spills; None leaves
the choice to the compiler.
"""

# Register caps of the generated exact kernels of the built-in estimators, by name: a cap, or
# ((fewest pixels, most pixels, cap), ...) where it depends on the image, both ends included
# (absent, or outside every band: the compiler's choice). benchmarks/register_caps.py times the
# candidates against each other.
GENERATED_REGISTERS = {
    "split": 64,
    "horizon": ((1920 * 1080, 1 << 40, 48),),
}

# Register caps of the lean "horizon" kernels by (fast math, layout), where no size band applies.
DEFAULTS = {
    (True, "full"): None,
    (True, "deinterleaved"): 48,
    (False, "deinterleaved"): 64,
}

# Where the fastest cap depends on the image: (fast math, layout) -> ((fewest pixels, most
# pixels, cap), ...), both ends included. The half-resolution pass takes the full layout's rule by
# its own texel count.
SIZE_REGISTERS = {
    (True, "full"): ((1280 * 720, 1920 * 1080, 56),),
    (True, "deinterleaved"): ((0, 1920 * 1080 - 1, 64), (3840 * 2160, 1 << 40, 40)),
}

# Threads a block of the deinterleaved kernel's launch (its register caps were chosen with it).
LAYERED_BLOCK_DIM = 128

# Register caps of the fast upsamples: per pixel, and per word (eight texels held in registers).
FAST_UPSAMPLE_REGISTERS = 32
FAST_UPSAMPLE_WORDS_REGISTERS = 64

# The word upsample runs in blocks of UPSAMPLE_LARGE_BLOCK threads from this many pixels up
# (256 below): it pays only on large images.
UPSAMPLE_LARGE_PIXELS = 1920 * 1080
UPSAMPLE_LARGE_BLOCK = 128

# The pair downsample from this many full-resolution pixels up on CUDA; wherever it fits on the
# CPU (one thread: fewer, longer threads are faster).
DOWNSAMPLE_PAIRS_MIN_PIXELS = 1920 * 1080
