"""The AO stage: one kernel family for every estimator.

- :mod:`~hbao_warp.ao.device`: the shared device functions (G-buffer readers, noise, slice
  geometry) and the two structs an estimator sees, ``AOConstants`` and ``Pixel``;
- :mod:`~hbao_warp.ao.estimators`: the estimator protocol and the built-ins ("horizon", "split",
  "gtao", "bitmask", "ssao_so");
- :mod:`~hbao_warp.ao.kernels`: :func:`make_kernel`, estimator (x floor) -> Warp kernel, and the
  per-frame constants;
- :mod:`~hbao_warp.ao.plan`: HBAO's speed variants (half resolution, deinterleaved, fast math)
  as the steps of one plan, built on :mod:`~hbao_warp.ao.lean`, :mod:`~hbao_warp.ao.upsample`
  and :mod:`~hbao_warp.ao.deinterleave`; :mod:`~hbao_warp.ao.temporal`: previous-frame reuse;
- :mod:`~hbao_warp.ao.api`: :func:`hbao_raw` and friends, the stage's Python face.
"""

from .api import AOResult, bent_normals, estimate, gtao, hbao_raw
from .estimators import Estimator, estimator_named, register_estimator, registered_estimators
from .gbuffer import depth_normals, resolve_ao_radius
from .kernels import make_kernel
from .plan import AOPlan

__all__ = ["AOPlan", "AOResult", "Estimator", "bent_normals", "depth_normals", "estimate", "estimator_named", "gtao",
           "hbao_raw", "make_kernel", "register_estimator", "registered_estimators", "resolve_ao_radius"]
