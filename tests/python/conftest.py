"""Shared pytest setup.

torch's compiler stack must be loaded before any MuJoCo EGL context in the process:
Mesa's llvmpipe and triton each bring an LLVM, and importing ``torch._dynamo`` (done by
torch's optimizers) after EGL is up segfaults (seen here; see robottt/sim/env.py).
"""

try:
    import torch  # noqa: F401
    import torch._dynamo  # noqa: F401
except ImportError:  # torch-free installs run the engine/sim tests only
    pass
