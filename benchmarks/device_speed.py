"""QMIX training throughput on CPU against GPU, at 8, 64 and 256 envs, for MlpPolicy and AttnPolicy.

    python benchmarks/device_speed.py                                  # CPU, and CUDA when available
    python benchmarks/device_speed.py --devices cpu --n-envs 8 64 --total-timesteps 20000
    python benchmarks/device_speed.py --set batch_size=128             # QMIX keyword overrides

Each run trains ``QMIX(policy, "simple_spread_v3", n_envs=n, device=d, seed=0)`` (VecSimpleSpread,
QMIX's defaults: one 32-episode update per collected episode, so the update-to-data ratio is the
same at every ``n``) for ``--total-timesteps`` env steps, updates included, and prints env steps
per wall-clock second and per CPU second of this process (the second is what compares code on a
shared machine; on a GPU the wall clock is the figure, since the CPU waits for the device). The
env itself always steps on the CPU (NumPy); the device holds the networks, the replay samples
and the updates. Devices that are not available are reported and skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch as th
from common import parse_overrides

from sb3_qmix import QMIX


def run(policy: str, n_envs: int, device: str, total_timesteps: int, overrides: dict) -> dict:
    start, cpu_start = time.perf_counter(), time.process_time()
    model = QMIX(policy, "simple_spread_v3", n_envs=n_envs, device=device, seed=0, **overrides)
    model.learn(total_timesteps)
    if device.startswith("cuda"):
        th.cuda.synchronize()
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return dict(
        policy=policy, n_envs=n_envs, device=device, env_steps=model.num_timesteps, updates=model._n_updates,
        steps_per_s=round(model.num_timesteps / wall), steps_per_cpu_s=round(model.num_timesteps / cpu),
        load=round(os.getloadavg()[0], 2),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", nargs="+", default=["MlpPolicy", "AttnPolicy"])
    parser.add_argument("--n-envs", nargs="+", type=int, default=[8, 64, 256])
    parser.add_argument("--devices", nargs="+", default=["cpu", "cuda"])
    parser.add_argument("--total-timesteps", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="QMIX keyword overrides")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    overrides = parse_overrides(args.set)

    devices = []
    for device in args.devices:
        if device.startswith("cuda") and not th.cuda.is_available():
            print(f"skipping {device}: no CUDA device visible (torch.cuda.is_available() is False)")
        else:
            devices.append(device)
    rows = []
    for policy in args.policies:
        for n_envs in args.n_envs:
            for device in devices:
                rows.append(run(policy, n_envs, device, args.total_timesteps, overrides))
                print(json.dumps(rows[-1]), flush=True)
    gpu = th.cuda.get_device_name(0) if any(d.startswith("cuda") for d in devices) else "none"
    print(f"{args.total_timesteps} env steps per run, {args.threads} CPU thread(s), GPU: {gpu}, overrides={overrides}")
    print("| policy | envs | device | env steps/s, wall | env steps per CPU second | updates |\n|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['policy']} | {row['n_envs']} | {row['device']} | {row['steps_per_s']:,} | "
              f"{row['steps_per_cpu_s']:,} | {row['updates']} |")


if __name__ == "__main__":
    main()
