"""Drive a fact policy server with the unchanged openpi-client from PyPI.

Usage: check.py WS_URL API_KEY
Prints one JSON line: the actions of the first request (for the Rust side to compare with the
in-process policy) and what was checked.
"""

import json
import sys

import numpy as np
from openpi_client import websocket_client_policy


def main() -> None:
    url, api_key = sys.argv[1], sys.argv[2]
    policy = websocket_client_policy.WebsocketClientPolicy(host=url, api_key=api_key)
    meta = policy.get_server_metadata()
    assert meta["server"] == "fact", meta
    horizon, dim = meta["action_horizon"], meta["action_dim"]
    keys = meta["keys"]
    state_dim = meta["observation"][keys["state"]]["shape"][0]
    window = (meta["window_len"], meta["wrench_dim"])

    obs = {k: np.zeros((224, 224, 3), dtype=np.uint8) for k in keys["images"]}
    obs[keys["state"]] = np.zeros(state_dim, dtype=np.float32)
    obs[keys["wrench"]] = np.zeros(window, dtype=np.float32)
    obs["prompt"] = "insert the plug"
    obs[keys["reset"]] = True
    obs[keys["noise_seed"]] = np.uint64(7)
    first = policy.infer(obs)
    actions = first["actions"]
    assert isinstance(actions, np.ndarray), type(actions)
    assert actions.shape == (horizon, dim), actions.shape
    assert actions.dtype == np.float32, actions.dtype
    assert np.isfinite(actions).all()
    assert first["policy_timing"]["infer_ms"] > 0
    assert "prev_total_ms" not in first["server_timing"]

    # The next step: three new windows since the last call, as float64, no seed, no reset.
    nxt = dict(obs)
    del nxt[keys["reset"]], nxt[keys["noise_seed"]]
    nxt[keys["wrench"]] = np.full((3,) + window, 0.25, dtype=np.float64)
    nxt[keys["state"]] = np.linspace(-1, 1, state_dim).astype(np.float64)
    second = policy.infer(nxt)
    assert second["actions"].shape == (horizon, dim)
    assert second["server_timing"]["prev_total_ms"] > 0

    # A bad request: the client raises with the server's text, which names the key.
    bad = dict(nxt)
    bad[keys["state"]] = np.zeros(state_dim + 1, dtype=np.float32)
    try:
        policy.infer(bad)
        raise AssertionError("a wrong state shape was accepted")
    except RuntimeError as e:
        assert keys["state"] in str(e), str(e)

    print(json.dumps({"actions": actions.tolist(), "state_dim": state_dim}))


if __name__ == "__main__":
    main()
