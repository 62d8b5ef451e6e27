"""Array plumbing shared by the AO, blur and composite stages: the G-buffer checks every stage
makes, moving arrays to a device, preallocated outputs, and packed memory access (four floats or
four mask bytes a word) for the kernels that read a block of texels at a time."""

from __future__ import annotations

import numpy as np
import warp as wp

from ._device import resolve_device
from .raster import GBuffer

wp.set_module_options({"enable_backward": False})


def check_gbuffer(gbuffer) -> tuple[int, int]:
    if not isinstance(gbuffer, GBuffer):
        raise ValueError(f"gbuffer must be a hbao_warp.GBuffer, got {type(gbuffer).__name__}")
    shape = tuple(gbuffer.depth.shape)
    if gbuffer.depth.ndim != 2 or gbuffer.depth.dtype != wp.float32:
        raise ValueError(f"gbuffer.depth must be a 2-D float32 array, got {gbuffer.depth.dtype} {shape}")
    if tuple(gbuffer.normal.shape) != shape or gbuffer.normal.dtype != wp.vec3:
        raise ValueError(f"gbuffer.normal must be a vec3 array of shape {shape}, got {gbuffer.normal.dtype} {gbuffer.normal.shape}")
    if tuple(gbuffer.mask.shape) != shape or gbuffer.mask.dtype != wp.bool:
        raise ValueError(f"gbuffer.mask must be a bool array of shape {shape}, got {gbuffer.mask.dtype} {gbuffer.mask.shape}")
    intr = np.asarray(gbuffer.intrinsics, dtype=np.float64)
    if intr.shape != (4,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
        raise ValueError(f"gbuffer.intrinsics must be (fx, fy, cx, cy) with fx, fy > 0, got {gbuffer.intrinsics!r}")
    return shape


def on_device(arr: wp.array, device) -> wp.array:
    return arr if arr.device == device else arr.to(device)


def gbuffer_arrays(gbuffer: GBuffer, device):
    dev = gbuffer.device if device is None else resolve_device(device)
    return dev, on_device(gbuffer.depth, dev), on_device(gbuffer.normal, dev), on_device(gbuffer.mask, dev)


def ao_input(ao, gbuffer: GBuffer, device) -> wp.array:
    """``ao``, (H, W) float32 ambient visibility over ``gbuffer`` (numpy or Warp), as a Warp array
    on ``device``; ValueError if it is not one of the G-buffer's shape, or if a numpy array holds
    non-finite values at covered pixels. A Warp array is not read back (that would cost a copy a
    frame): whatever it holds, the blur and the composite write finite values."""
    shape = tuple(gbuffer.depth.shape)
    if isinstance(ao, np.ndarray):
        if ao.shape == shape and np.issubdtype(ao.dtype, np.number):
            covered = gbuffer.mask.numpy().astype(bool)
            bad = int(np.count_nonzero(~np.isfinite(ao[covered])))
            if bad:
                raise ValueError(f"ao has {bad} covered pixels that are not finite (ambient visibility is in [0, 1])")
        ao = wp.array(np.ascontiguousarray(ao, dtype=np.float32), dtype=wp.float32, device=device)
    if not isinstance(ao, wp.array) or tuple(ao.shape) != shape or ao.dtype != wp.float32:
        raise ValueError(f"ao must be a float32 array of shape {shape} (the gbuffer's), "
                         f"got {getattr(ao, 'dtype', type(ao))} {getattr(ao, 'shape', '')}")
    return on_device(ao, device)


def output_array(out, shape, dtype, device) -> wp.array:
    """``out`` checked against the shape, dtype and device a stage writes, or a new array.

    Preallocated outputs let a frame be repeated (timed, or captured in a CUDA graph) without
    allocating.
    """
    if out is None:
        return wp.empty(shape, dtype=dtype, device=device)
    if not isinstance(out, wp.array) or tuple(out.shape) != tuple(shape) or out.dtype != dtype or out.device != device:
        raise ValueError(f"out must be a {dtype.__name__} Warp array of shape {tuple(shape)} on {device}")
    return out


@wp.func
def mask_depth(covered: bool, z: float) -> float:
    """Depth ``z`` where ``covered`` and ``z`` is a usable depth (finite, > 0), else 0: the value
    :func:`covered_depth_at` gives, from a mask value and a depth already loaded (for kernels that
    load a block's depths together and drop the background ones after the load)."""
    if covered and wp.isfinite(z) and z > 0.0:
        return z
    return 0.0


# A 16-byte load or store of four floats (``ptr`` + 16 ``word`` bytes, which must be 16-byte
# aligned): one instruction where a vec4 element, whose type is only 4-byte aligned, takes four.
@wp.func_native("""
float* p = reinterpret_cast<float*>(ptr) + 4 * (size_t)word;
#if defined(__CUDA_ARCH__)
*reinterpret_cast<float4*>(p) = make_float4(v0, v1, v2, v3);
#else
p[0] = v0; p[1] = v1; p[2] = v2; p[3] = v3;
#endif
""")
def store_word(ptr: wp.uint64, word: int, v0: float, v1: float, v2: float, v3: float):
    ...


@wp.func_native("""
const float* p = reinterpret_cast<const float*>(ptr) + 4 * (size_t)word;
#if defined(__CUDA_ARCH__)
float4 v = *reinterpret_cast<const float4*>(p);
return wp::vec4(v.x, v.y, v.z, v.w);
#else
return wp::vec4(p[0], p[1], p[2], p[3]);
#endif
""")
def load_word(ptr: wp.uint64, word: int) -> wp.vec4:
    ...


@wp.func
def word_byte_set(word: int, byte: int) -> bool:
    """Whether byte ``byte`` of a 32-bit mask word (four ``wp.bool``, 0 or 1) is set."""
    return ((word >> (8 * byte)) & 255) != 0


@wp.func
def word_depth(word: int, byte: int, z: float) -> float:
    """Depth ``z`` if byte ``byte`` of the mask word is set and ``z`` is a usable depth, else 0."""
    return mask_depth(word_byte_set(word, byte), z)


def mask_words_fit(width: int, mask) -> bool:
    """Whether the (H, ``width``) ``mask`` can be read a 32-bit word, four pixels of a row, at a
    time: the width a multiple of 4, the mask contiguous and its address a multiple of 4."""
    return width % 4 == 0 and mask.is_contiguous and mask.ptr is not None and mask.ptr % 4 == 0


def words_aligned(*arrays) -> bool:
    """Whether every float array can be read or written four floats at a time
    (:func:`load_word`, :func:`store_word`): contiguous, its address a multiple of 16."""
    return all(a.is_contiguous and a.ptr is not None and a.ptr % 16 == 0 for a in arrays)
