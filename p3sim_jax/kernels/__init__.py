"""Backend-specific kernels for Psi: the same maths as the model's plain definitions, in the
form each backend runs fastest. The model (p3sim_jax.model) calls these and never asks which
backend it is on; this package asks `backend.platform()`, its one backend picker (the
platform of the mesh the program is built on, else jax's default backend).

- backend.py             platform(mesh=None): "cpu" | "gpu" | "tpu".
- matmul.py              dense(): projections; on CPU a custom VJP keeps all three dots of a
                         projection on XLA:CPU's fast bf16 path.
- qkv.py                 qkv_projection(): x Wq, x Wk, x Wv; on CPU one joined projection.
- attention.py           causal_attention(impl): "xla", "chunked", "blockwise" (CPU),
                         "splash" (TPU), "cudnn" (GPU) and "auto" (one of the last three by
                         platform; cudnn falls back to "chunked" where it does not apply).
- blockwise_attention.py the "blockwise" kernel: query blocks, hand-written backward pass.
- cached_attention.py    cached_attention(): new tokens over a KV cache with a write
                         position per row (sampling), and the cache's dtype per backend.

Every kernel is tested against the plain maths it replaces (tests/test_kernels.py,
test_matmul.py, test_blockwise_attention.py).
"""

from p3sim_jax.kernels import backend
from p3sim_jax.kernels.attention import causal_attention
from p3sim_jax.kernels.cached_attention import cache_dtype, cached_attention
from p3sim_jax.kernels.matmul import dense
from p3sim_jax.kernels.qkv import qkv_projection

__all__ = ["backend", "dense", "qkv_projection", "causal_attention", "cached_attention", "cache_dtype"]
