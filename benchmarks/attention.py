"""Time one AttnPolicy agent forward+backward on a QMIX-sized batch, for attention variants.

    python benchmarks/attention.py [--repeats 10]

Compares, in one run, the shipped agent (last block computes only the id token, the one the Q
head reads) with the same block over all tokens and with PyTorch's ``nn.TransformerEncoderLayer``.
"""

from __future__ import annotations

import argparse
import time

import torch as th
from torch import nn

from sb3_qmix.envs.entities import find_entity_layout
from sb3_qmix.qmix import agents


def timed(fn, repeats: int) -> float:
    for _ in range(2):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    class _Env:
        metadata = {"name": "simple_spread_v3"}

    layout = find_entity_layout(_Env(), 18, 3)
    x = th.randn(32 * 26, 3, 18)  # one QMIX minibatch: 32 episodes x 26 steps, 3 agents

    def step(net: nn.Module) -> None:
        q, _ = net(x)
        q.sum().backward()

    th.manual_seed(0)
    ours = agents.AttnAgent(18, 3, 5, layout)
    rows = [("hand-written block, first token only in the last block (shipped)", timed(lambda: step(ours), args.repeats))]

    class FullBlocks(agents.AttnAgent):
        def forward(self, obs, hidden=None):  # every token through every block
            B = obs.shape[0]
            flat = obs.reshape(B * self.n_agents, self.obs_dim)
            ids = self.id_embed(self.agent_ids).repeat(B, 1).unsqueeze(1)
            h = th.cat([ids, self.tokens(flat)], dim=1)
            for block in self.encoder:
                h = block(h)
            return self.head(h[:, 0]).view(B, self.n_agents, self.n_actions), hidden

    full = FullBlocks(18, 3, 5, layout)
    full.load_state_dict(ours.state_dict())
    with th.no_grad():
        gap = (full(x)[0] - ours(x)[0]).abs().max().item()
    rows.append(("hand-written block, all tokens", timed(lambda: step(full), args.repeats)))

    class TorchLayer(FullBlocks):
        def __init__(self, *a):
            super().__init__(*a)
            layer = nn.TransformerEncoderLayer(32, 4, dim_feedforward=64, dropout=0.0, batch_first=True)
            self.encoder = nn.ModuleList([layer])

    rows.append(("nn.TransformerEncoderLayer, all tokens", timed(lambda: step(TorchLayer(18, 3, 5, layout)), args.repeats)))
    print(f"AttnAgent forward+backward, batch {tuple(x.shape)}, {args.threads} thread(s)")
    print("| variant | ms |\n|---|---|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} |")
    print(f"max |Q(first token only) - Q(all tokens)| = {gap:.2e} (same weights)")


if __name__ == "__main__":
    main()
