"""Serve a bundle over openpi's websocket protocol, so openpi's clients (`openpi-client`'s
WebsocketClientPolicy, its LIBERO example) drive a FreqFM policy.

    python -m freqfm_jax.serve --checkpoint runs/libero_freqfm_pi0/export [--port 8000]

The protocol, as openpi-client 0.1.2 speaks it: on connect the server sends its metadata (one
msgpack binary frame); then each binary frame from the client is an observation dict (msgpack
with openpi's numpy extension, openpi_client.msgpack_numpy), answered by one binary frame
{"actions": float32 [H, 7] (unbatched request) or [B, H, 7], "server_timing": {"infer_ms",
"prev_total_ms" from the second request on}}. A request that fails (not msgpack, not a dict, a
field missing) is answered as openpi's server does: a text frame with the traceback (the client
raises it), then a close with 1011; the other connections, and new ones, are served on.

Observation keys (ours, or openpi's LIBERO keys):
    "instruction" | "prompt"           -> the instruction (str or UTF-8 bytes)
    "state" | "observation/state"      -> float [8] (or [B, 8]): eef position, axis-angle, fingers
    "object_state"                     -> float [12, 25] (state observation modes; zeros in
                                          "pixels", which does not read it)
    "images" | ("observation/image", "observation/wrist_image")
                                       -> uint8 [2, S, S, 3] (pixel modes: agentview, wrist;
                                          S = the bundle's model.image_size, our renderer's view)
Request i (counted over all connections, in arrival order) draws with fold_in(key(seed), i):
a server's answers are reproducible given the seed and the order of requests.
"""
import argparse
import http
import logging
import threading
import time
import traceback

import jax
import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.sync import server as ws_server

from freqfm_jax import embodiment
from freqfm_jax import observation as observation_lib
from freqfm_jax import policy as policy_lib

log = logging.getLogger("freqfm_jax.serve")


# openpi_client.msgpack_numpy's wire format (arrays as dicts of raw bytes, dtype and shape),
# written out here so the server does not depend on the client package.
def _pack_array(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_pack_array)


def unpackb(data: bytes):
    return msgpack.unpackb(data, object_hook=_unpack_array)


def _field(obs: dict, *names):
    for name in names:
        if name in obs:
            return obs[name]
    return None


def _require(obs: dict, *names):
    value = _field(obs, *names)
    if value is None:
        raise ValueError(f"observation lacks {' (or '.join(repr(n) for n in names)}"
                         f"{')' * (len(names) - 1)}")
    return value


def to_policy_input(obs, mode: str, image_size: int | None = None) -> dict:
    """A request's observation dict (ours or openpi's LIBERO keys) -> policy.sample's input for
    a bundle of observation mode `mode` (pixel modes: of `image_size` images); a missing field,
    or images of another size, raises ValueError naming it."""
    if not isinstance(obs, dict):
        raise ValueError(f"a request must be an observation dict, got {type(obs).__name__}")
    out = {}
    if "tokens" in obs and "token_mask" in obs:
        out["tokens"], out["token_mask"] = obs["tokens"], obs["token_mask"]
    else:
        out["instruction"] = _require(obs, "instruction", "prompt")
    out["state"] = np.asarray(_require(obs, "state", "observation/state"), np.float32)
    batch = out["state"].shape[:-1]  # () for one observation, as openpi's LIBERO client sends
    if observation_lib.uses_objects(mode):
        out["object_state"] = _require(obs, "object_state")
    else:  # "pixels" does not read it; prepare wants the field
        out["object_state"] = np.zeros(
            batch + (embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES), np.float32)
    if observation_lib.uses_pixels(mode):
        images = _field(obs, "images")
        if images is None:
            views = [_require(obs, "observation/image"), _require(obs, "observation/wrist_image")]
            images = np.stack([np.asarray(v) for v in views], axis=-4)
        out["images"] = np.asarray(images, np.uint8)
        size = (image_size, image_size, 3)
        if image_size is not None and out["images"].shape[-3:] != size:
            # no resizing here: the bundle was trained on its renderer's images of one size
            raise ValueError(f"observation images (images, or observation/image and "
                             f"observation/wrist_image) must be uint8 {list(size)} per camera, "
                             f"got {list(out['images'].shape)}")
    return out


class PolicyServer:
    """The policy behind openpi's protocol, one thread per connection; sampling is serialised
    (one device, and the request counter must follow the order the answers are drawn in)."""

    def __init__(self, policy, seed: int = 0):
        self.policy, self.seed = policy, seed
        self.mode = policy.config.model.observation
        self.key, self.requests = jax.random.key(seed), 0
        self._lock = threading.Lock()
        self.metadata = {
            "policy": "freqfm-jax", "observation_mode": self.mode,
            "action_horizon": int(policy.stats.horizon), "action_dim": embodiment.ACTION_DIM,
            "image_size": int(policy.config.model.image_size)
            if observation_lib.uses_pixels(self.mode) else None,
            "seed": seed}

    def infer(self, obs) -> dict:
        inputs = to_policy_input(obs, self.mode, self.metadata["image_size"])
        with self._lock:
            rng = jax.random.fold_in(self.key, self.requests)
            self.requests += 1
            actions = np.asarray(self.policy.sample(inputs, rng), np.float32)
        if inputs["state"].ndim == 1:
            actions = actions[0]  # [H, 7] for one observation
        return {"actions": actions}

    def handle(self, conn) -> None:
        peer = conn.remote_address  # the socket may be gone by the time it closes
        log.info("connection from %s opened", peer)
        conn.send(packb(self.metadata))
        prev_total = None
        while True:
            try:
                message = conn.recv()
                start = time.monotonic()
                if isinstance(message, str):
                    raise ValueError("a request must be a binary msgpack frame, got text")
                answer = self.infer(unpackb(message))
                answer["server_timing"] = {"infer_ms": (time.monotonic() - start) * 1000}
                if prev_total is not None:  # includes the send: known only a request later
                    answer["server_timing"]["prev_total_ms"] = prev_total * 1000
                conn.send(packb(answer))
                prev_total = time.monotonic() - start
            except ConnectionClosed:
                log.info("connection from %s closed", peer)
                return
            except Exception:
                # openpi's reply to a failed request; unlike openpi, only this connection ends.
                log.exception("request from %s failed", peer)
                try:
                    conn.send(traceback.format_exc())
                    conn.close(CloseCode.INTERNAL_ERROR,
                               "Internal server error. Traceback included in previous frame.")
                except ConnectionClosed:
                    pass
                return


def _health_check(conn, request):
    if request.path == "/healthz":  # openpi's liveness probe
        return conn.respond(http.HTTPStatus.OK, "OK\n")
    return None


def make_server(policy, host: str = "0.0.0.0", port: int = 8000, seed: int = 0):
    """A websockets Server (call serve_forever(); shutdown() stops it); port 0 picks a free one
    (server.socket.getsockname()[1])."""
    handler = PolicyServer(policy, seed)
    # openpi's settings: no compression (arrays do not compress), no message size limit.
    return ws_server.serve(handler.handle, host, port, compression=None, max_size=None,
                           process_request=_health_check)


def warm_up(policy) -> None:
    """Compile the sampler before listening, so that a client's first request is not the one that
    waits for XLA; it draws outside the request counter."""
    mode = policy.config.model.observation
    obs = {"instruction": "warm up", "state": np.zeros(embodiment.STATE_DIM, np.float32),
           "object_state": np.zeros((embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES),
                                    np.float32)}
    if observation_lib.uses_pixels(mode):
        size = policy.config.model.image_size
        obs["images"] = np.zeros((embodiment.NUM_CAMERAS, size, size, 3), np.uint8)
    # fold_in as a request does: it compiles too
    np.asarray(policy.sample(obs, jax.random.fold_in(jax.random.key(0), 0)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="an exported bundle's directory")
    parser.add_argument("--host", default="0.0.0.0")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--seed", type=int, default=0, help="the sampler's noise seed")
    args = parser.parse_args(argv)
    # force: absl (imported with jax) has installed a root handler already; INFO for our lines
    # only (orbax's are many)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s", force=True)
    log.setLevel(logging.INFO)
    policy = policy_lib.load(args.checkpoint)
    warm_up(policy)
    with make_server(policy, args.host, args.port, args.seed) as server:
        log.info("serving %s on ws://%s:%d", args.checkpoint, args.host,
                 server.socket.getsockname()[1])
        server.serve_forever()


if __name__ == "__main__":
    main()
