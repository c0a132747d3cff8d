"""An openpi-style policy server for the transport bench: websockets + msgpack with numpy
arrays, on loopback only, the shape of openpi's ``WebsocketPolicyServer``.

On connect it sends ``msgpack({})`` (openpi's default metadata); then it answers each
observation (a msgpack map with numpy arrays packed as ``{b"__ndarray__": True, b"data":
bytes, b"dtype": str, b"shape": list}``, as ``openpi_client.msgpack_numpy``) with the null
policy's chunk: the state repeated over the horizon when it has the action's dimension,
else zeros — the same answer ``robottt-serve --policy null`` gives — and openpi's
``server_timing``: ``infer_ms``, and ``prev_total_ms`` / ``prev_cpu_ms``, here the previous
request's wall and thread CPU time from its message in to its reply written (as
robottt-serve's openpi endpoint measures them), so that benches/transport.py compares the
two servers' own time. The client side
(:class:`WsClient`) is what a robot process would run; ``openpi_client``'s
``WebsocketClientPolicy`` works against it too.

    python benches/ws_peer.py --port 0    # prints "listening 127.0.0.1:<port>"
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time

import msgpack
import numpy as np

HOST = "127.0.0.1"


def _pack_default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"cannot pack arrays of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {
            b"__ndarray__": True,
            b"data": arr.tobytes(),
            b"dtype": arr.dtype.str,
            b"shape": list(arr.shape),
        }
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _unpack_hook(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes):
    # str keys as str, bin marker keys as bytes: openpi_client.msgpack_numpy.unpackb.
    return msgpack.unpackb(data, object_hook=_unpack_hook)


def null_policy(obs: dict, horizon: int, action_dim: int) -> dict:
    state = np.asarray(obs["state"], dtype=np.float32)
    if state.size == action_dim:
        chunk = np.repeat(state.reshape(1, -1), horizon, axis=0)
    else:
        chunk = np.zeros((horizon, action_dim), np.float32)
    return {"actions": chunk}


async def serve(port: int, horizon: int, action_dim: int) -> None:
    from websockets.asyncio.server import serve as ws_serve

    async def handler(ws):
        await ws.send(packb({}))
        prev_total = None
        async for message in ws:
            t_in, cpu_in = time.perf_counter(), time.thread_time()
            obs = unpackb(message)
            t_infer = time.perf_counter()
            action = null_policy(obs, horizon, action_dim)
            timing = {"infer_ms": (time.perf_counter() - t_infer) * 1e3}
            if prev_total is not None:
                timing["prev_total_ms"], timing["prev_cpu_ms"] = (v * 1e3 for v in prev_total)
            action["server_timing"] = timing
            await ws.send(packb(action))
            prev_total = (time.perf_counter() - t_in, time.thread_time() - cpu_in)

    async with ws_serve(handler, HOST, port, compression=None, max_size=None) as server:
        bound = server.sockets[0].getsockname()[1]
        print(f"listening {HOST}:{bound}", flush=True)
        await asyncio.get_running_loop().create_future()


class WsClient:
    """The robot side: one websocket connection, one request at a time."""

    def __init__(self, port: int):
        from websockets.sync.client import connect

        self._ws = connect(f"ws://{HOST}:{port}", compression=None, max_size=None)
        self.metadata = unpackb(self._ws.recv())

    def infer(self, obs: dict) -> np.ndarray:
        self._ws.send(packb(obs))
        return unpackb(self._ws.recv())["actions"]

    def close(self) -> None:
        self._ws.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (0: any free one)")
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--action-dim", type=int, default=14)
    a = p.parse_args(argv)
    try:
        asyncio.run(serve(a.port, a.horizon, a.action_dim))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
