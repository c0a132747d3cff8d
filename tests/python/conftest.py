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


def pytest_unconfigure(config):
    """Shut down every thread pool still alive: portal (tests of robottt.robots) clears
    concurrent.futures' registry of pools at import, so an idle pool's workers are never
    told to exit and the interpreter would wait on them forever at exit."""
    import gc
    from concurrent.futures import ThreadPoolExecutor

    for obj in gc.get_objects():
        # type(), not isinstance(): the latter reads __class__ of lazy proxies (torch's warn)
        if issubclass(type(obj), ThreadPoolExecutor):
            obj.shutdown(wait=False, cancel_futures=True)
