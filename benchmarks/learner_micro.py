"""The learner's small choices, measured (issue 5): Adam's implementation, NumPy against
torch inference at acting batch sizes, and a compact (float16) replay buffer.

Each variant is timed in the same process, interleaved over ``--rounds`` rounds, so a
busy machine slows all of them alike; the JSON holds the median and range per variant.

    python benchmarks/learner_micro.py [--rounds 5] [--json docs/results/bench_learner.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ceda.agents.network import QNetwork
from ceda.config import write_text_atomic

D, N, A = 140, 2, 5  # the paper's per-drone observation, drones, actions


def update_ms(kind: str, batch: int, reps: int = 150) -> float:
    torch.manual_seed(0)
    net, tgt = QNetwork(N * D, (256, 256, 128), A), QNetwork(N * D, (256, 256, 128), A)
    kw = {"fused": True} if kind == "fused" else {"foreach": kind == "foreach"}
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, **kw)
    x, y = torch.randn(batch, N, N * D), torch.randn(batch, N)
    a = torch.randint(0, A, (batch, N))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        with torch.no_grad():
            v = tgt(x).max(-1).values
        q = net(x).gather(-1, a[..., None])[..., 0]
        loss = ((y + 0.99 * v - q) ** 2).sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[20:]) * 1e3)


def forward_us(kind: str, rows: int, reps: int = 2000) -> float:
    net = QNetwork(N * D, (256, 256, 128), A).eval()
    x = np.random.default_rng(0).random((rows, N * D), dtype=np.float32)
    weights = [
        (m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
        for m in net.modules()
        if isinstance(m, torch.nn.Linear)
    ]

    def numpy_forward(h: np.ndarray) -> np.ndarray:
        for i, (w, b) in enumerate(weights):
            h = h @ w + b
            if i < len(weights) - 1:
                np.maximum(h, 0.0, out=h)
        return h

    if kind == "numpy":
        ref = net(torch.from_numpy(x)).detach().numpy()
        np.testing.assert_allclose(numpy_forward(x), ref, rtol=1e-4, atol=1e-5)
    t0 = time.perf_counter()
    for _ in range(reps):
        if kind == "numpy":
            numpy_forward(x)
        else:
            with torch.no_grad():
                net(torch.from_numpy(x))
    return (time.perf_counter() - t0) / reps * 1e6


def sample_us(dtype: str, batch: int = 128, size: int = 50_000, reps: int = 2000) -> float:
    rng = np.random.default_rng(0)
    obs = (rng.random((size, N, D)) < 0.3).astype(np.float16 if dtype == "float16" else np.float32)
    nxt = obs.copy()
    t0 = time.perf_counter()
    for _ in range(reps):
        idx = rng.integers(0, size, batch)
        o, o2 = obs[idx], nxt[idx]
        if dtype == "float16":  # the learner needs float32
            o, o2 = o.astype(np.float32), o2.astype(np.float32)
        torch.from_numpy(o), torch.from_numpy(o2)
    return (time.perf_counter() - t0) / reps * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = {
        **{
            f"update_ms/{k}/batch{b}": (update_ms, (k, b))
            for k in ("forloop", "foreach", "fused")
            for b in (128, 256)
        },
        **{
            f"forward_us/{k}/rows{r}": (forward_us, (k, r))
            for k in ("torch", "numpy")
            for r in (2, 16, 512)
        },
        **{f"sample_us/{d}": (sample_us, (d,)) for d in ("float32", "float16")},
    }
    values: dict[str, list[float]] = {k: [] for k in cases}
    for r in range(args.rounds):
        for name, (fn, fargs) in cases.items():
            values[name].append(fn(*fargs))  # type: ignore[operator]
        print(f"round {r + 1}/{args.rounds} done", flush=True)
    result = {
        "command": "python benchmarks/learner_micro.py",
        "machine": {
            "cpus": torch.get_num_threads(),
            "platform": platform.platform(),
            "torch": torch.__version__,
        },
        "results": {
            k: {"median": float(np.median(v)), "min": float(min(v)), "max": float(max(v))}
            for k, v in values.items()
        },
    }
    for k, v in result["results"].items():
        print(f"{k:32s} {v['median']:9.2f}  [{v['min']:.2f}, {v['max']:.2f}]")
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
