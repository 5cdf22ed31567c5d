"""Planner speed against pytorch_mppi, side by side in one run.

MPPI (and CEM with the same number of rollouts) at N samples and horizon H on the
Pendulum-v1 dynamics, in milliseconds per plan; pytorch_mppi's ``MPPI.command`` at the
same N, H, lambda and noise, given the very same dynamics and cost callables. Then a
closed-loop return for both, so the speed is at equal quality, and how the time scales
in N and in H.

Run: ``python benchmarks/planners.py [--quick] [--device cuda] [--out results.json]``.
Timings are medians over repeated calls, the contenders interleaved round by round so
that load on a shared machine hits them alike.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

import mbplan
from mbplan import CEM, MPC, MPPI

# Every contender compiles the same Pendulum functions at several batch sizes; lift
# dynamo's per-function recompile limit so none silently falls back to eager.
torch._dynamo.config.recompile_limit = 64
torch._dynamo.config.cache_size_limit = 64

TASK = mbplan.make_task("Pendulum-v1")
STATE = [-1.0, 0.0, 0.0]  # hanging down, at rest: the hardest start


def running_cost(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """pytorch_mppi's running-cost signature over mbplan's Pendulum cost."""
    return TASK.cost(x, u, x)


def make_peer(n: int, h: int, device: str, compiled: bool) -> Any:
    from pytorch_mppi import MPPI as PeerMPPI

    dyn, cost = TASK.dynamics, running_cost
    if compiled:
        dyn, cost = torch.compile(dyn, dynamic=False), torch.compile(cost, dynamic=False)
    return PeerMPPI(
        dyn,
        cost,
        3,
        torch.tensor([[1.0]], device=device),
        num_samples=n,
        horizon=h,
        lambda_=1.0,
        u_min=torch.tensor([-2.0], device=device),
        u_max=torch.tensor([2.0], device=device),
        device=device,
    )


def make_ours(kind: str, n: int, h: int, device: str, compiled: bool, seed: int = 0) -> MPC:
    if kind == "mppi":
        planner: mbplan.Planner = MPPI(
            [-2.0], [2.0], n, noise_std=1.0, temperature=1.0, seed=seed, device=device
        )
    else:
        planner = CEM([-2.0], [2.0], n, iterations=1, seed=seed, device=device)
    return MPC.for_model(TASK.dynamics, TASK.cost, planner, h, compile=compiled)


def callables_alone(n: int, h: int, device: str) -> Callable[[], Any]:
    """H eager calls of the dynamics and the cost on N states, and nothing else.

    Every contender calls these same two callables H times per plan, so in eager mode this
    is the floor of any planner's time, and the peer's time over it bounds how much faster
    than the peer an eager planner can be, whatever it does with its own operations.
    """
    x0 = torch.tensor(STATE, device=device).expand(n, 3).T.contiguous().T  # column-major, as the rollout's
    u = torch.zeros(h, n, 1, device=device)

    @torch.inference_mode()
    def run() -> torch.Tensor:
        x, total = x0, torch.zeros(n, device=device)
        for t in range(h):
            nxt = TASK.dynamics(x, u[t])
            total += TASK.cost(x, u[t], nxt)
            x = nxt
        return total

    return run


def contenders(n: int, h: int, device: str, main_table: bool = True) -> dict[str, Callable[[], Any]]:
    x = torch.tensor(STATE, device=device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    out: dict[str, Callable[[], Any]] = {}
    if main_table:  # the main comparison has the floor every eager contender pays, and CEM
        floor = callables_alone(n, h, device)
        out["dynamics and cost alone (eager)"] = lambda: (floor(), sync())
    for compiled in (False, True):
        tag = " (compiled)" if compiled else ""
        peer = make_peer(n, h, device, compiled)
        out[f"pytorch_mppi{tag}"] = lambda p=peer: (p.command(x), sync())
        mpc = make_ours("mppi", n, h, device, compiled)
        out[f"mbplan MPPI{tag}"] = lambda m=mpc: (m.act(x), sync())
        if main_table:
            cem = make_ours("cem", n, h, device, compiled)
            out[f"mbplan CEM 1 iter{tag}"] = lambda m=cem: (m.act(x), sync())
    return out


def time_interleaved(fns: dict[str, Callable[[], Any]], reps: int, warmup: int = 3) -> dict[str, float]:
    """Median milliseconds per call of each function, calls interleaved."""
    for f in fns.values():
        for _ in range(warmup):  # the first compiled call pays the compile
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: float(np.median(v)) for k, v in times.items()}


def closed_loop_returns(n: int, h: int, seeds: list[int], device: str) -> dict[str, list[float]]:
    """200-step Pendulum returns from Gymnasium's resets for our MPPI and the peer."""
    results: dict[str, list[float]] = {"pytorch_mppi": [], "mbplan MPPI": []}
    for seed in seeds:
        for name in results:
            env = TASK.make_env()
            obs, _ = env.reset(seed=seed)
            if name == "pytorch_mppi":
                torch.manual_seed(seed)  # the peer draws from the global RNG
                peer = make_peer(n, h, device, compiled=False)

                def act(o: np.ndarray, p: Any = peer) -> np.ndarray:
                    return p.command(torch.as_tensor(o, device=device)).cpu().numpy()
            else:
                mpc = make_ours("mppi", n, h, device, compiled=False, seed=seed)

                def act(o: np.ndarray, m: MPC = mpc) -> np.ndarray:
                    return m.act(o)

            total, done = 0.0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(act(obs))
                total += float(reward)
                done = terminated or truncated
            results[name].append(total)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=8192)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true", help="fewer reps, no scaling sweep")
    parser.add_argument("--seeds", type=int, default=10, help="closed-loop episodes per contender")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    reps = 10 if args.quick else args.reps
    n, h, dev = args.samples, args.horizon, args.device
    machine = dict(
        python=platform.python_version(),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        cpu=platform.processor() or platform.machine(),
        device=torch.cuda.get_device_name() if dev.startswith("cuda") else "cpu",
    )
    print(f"machine: {machine}")
    results: dict[str, Any] = dict(machine=machine, samples=n, horizon=h, reps=reps)

    main_times = time_interleaved(contenders(n, h, dev), reps)
    results["ms_per_plan"] = main_times
    print(f"\nms per plan, N={n}, H={h} (median of {reps}):")
    peer = main_times["pytorch_mppi"]
    for k, v in main_times.items():
        print(f"  {k:32s} {v:8.2f} ms   {peer / v:5.2f}x pytorch_mppi's rate   {1e3 / v:7.1f} Hz")

    seeds = list(range(args.seeds))
    rets = closed_loop_returns(n, h, seeds, dev)
    results["closed_loop_returns"] = rets
    print(f"\nclosed-loop Pendulum-v1 returns (200 steps, seeds {seeds}, eager):")
    for k, v in rets.items():
        print(f"  {k:16s} mean {np.mean(v):8.1f}   {[round(r, 1) for r in v]}")

    if not args.quick:
        scaling: dict[str, dict[str, dict[str, float]]] = {"N": {}, "H": {}}
        for n_i in (1024, 4096, 8192, 16384, 32768):
            scaling["N"][str(n_i)] = time_interleaved(
                contenders(n_i, h, dev, main_table=False), max(5, reps // 3)
            )
        for h_i in (10, 20, 40, 80):
            scaling["H"][str(h_i)] = time_interleaved(
                contenders(n, h_i, dev, main_table=False), max(5, reps // 3)
            )
        results["scaling"] = scaling
        for axis, rows in scaling.items():
            print(f"\nscaling in {axis} (ms per plan):")
            names = list(next(iter(rows.values())))
            print("  " + f"{axis:>6s} " + " ".join(f"{k:>26s}" for k in names))
            for val, row in rows.items():
                print("  " + f"{val:>6s} " + " ".join(f"{row[k]:26.2f}" for k in names))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
