"""Time one AttnPolicy agent forward+backward on a QMIX-sized batch, for attention variants.

    python benchmarks/attention.py [--repeats 20]

Compares, in one run and on the same weights, the shipped agent (one block folded into per-agent
weights, ``AttnAgent._folded_features``) with the token path it computes the same function as
(``AttnAgent.fold = False``: the last block computes only the id token, the one the Q head
reads), that path with PyTorch's ``scaled_dot_product_attention``, the block over all tokens,
and PyTorch's ``nn.TransformerEncoderLayer``. Times are the fastest of ``--repeats`` calls in
CPU time of this process (robust to other jobs on a shared machine).
"""

from __future__ import annotations

import argparse
import copy
import time

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_qmix.envs.entities import find_entity_layout
from sb3_qmix.qmix import agents


def timed(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        fn()
        best = min(best, time.process_time() - start)
    return best * 1000


class SdpaBlock(agents.EntityAttentionBlock):
    """The first-token block with ``F.scaled_dot_product_attention`` for the attention itself."""

    def forward(self, x: th.Tensor, first_only: bool = False) -> th.Tensor:
        M, L, E = x.shape
        H, d = self.n_heads, self.head_dim
        q, k, v = self.qkv(x).view(M, L, 3, H, d).permute(2, 0, 3, 1, 4)  # each (M, H, L, d)
        if first_only:
            q, x = q[:, :, :1], x[:, :1]
        attended = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(M, -1, E)
        x = self.norm1(x + self.out(attended))
        return self.norm2(x + self.ff(x))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20)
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

    def no_grad(net: nn.Module) -> None:
        with th.no_grad():
            net(x)

    th.manual_seed(0)
    ours = agents.AttnAgent(18, 3, 5, layout)
    tokens = copy.deepcopy(ours)
    tokens.fold = False
    sdpa = copy.deepcopy(tokens)
    sdpa.encoder[0].__class__ = SdpaBlock

    class FullBlocks(agents.AttnAgent):
        def features(self, obs, hidden=None):  # every token through every block
            B = obs.shape[0]
            flat = obs.reshape(B * self.n_agents, self.obs_dim)
            ids = self.id_embed(self.agent_ids).repeat(B, 1).unsqueeze(1)
            h = th.cat([ids, self.tokens(flat)], dim=1)
            for block in self.encoder:
                h = block(h)
            return self.head[:-1](h[:, 0]).view(B, self.n_agents, -1), hidden

    full = FullBlocks(18, 3, 5, layout)
    full.load_state_dict(ours.state_dict())

    class TorchLayer(FullBlocks):
        def __init__(self, *a):
            super().__init__(*a)
            layer = nn.TransformerEncoderLayer(32, 4, dim_feedforward=64, dropout=0.0, batch_first=True)
            self.encoder = nn.ModuleList([layer])

    mlp = agents.MlpAgent(18, 3, 5)
    variants = [
        ("folded one block (shipped)", ours),
        ("token path, first token only in the last block", tokens),
        ("token path, first token only, scaled_dot_product_attention", sdpa),
        ("hand-written block, all tokens", full),
        ("nn.TransformerEncoderLayer, all tokens", TorchLayer(18, 3, 5, layout)),
        ("MlpAgent (for scale)", mlp),
    ]
    with th.no_grad():
        reference = ours(x)[0]
        gaps = {name: (net(x)[0] - reference).abs().max().item() for name, net in variants[1:4]}
    print(f"AttnAgent forward+backward, batch {tuple(x.shape)}, {args.threads} thread(s), best of {args.repeats}, CPU ms")
    print("| variant | forward + backward | forward without autograd |\n|---|---|---|")
    for name, net in variants:
        with_grad, without = timed(lambda net=net: step(net), args.repeats), timed(lambda net=net: no_grad(net), args.repeats)
        print(f"| {name} | {with_grad:.2f} | {without:.2f} |")
    for name, gap in gaps.items():
        print(f"max |Q(shipped) - Q({name})| = {gap:.2e} (same weights)")


if __name__ == "__main__":
    main()
