#!/usr/bin/env python3
"""PyTorch CPU reference benchmark of scoopnet's three nets.

What it measures
    Throughput of the same nets that `server/models/src/nets/layers.rs` (`ConvStack`,
    `DynamicsHalf`), `dynamics.rs` (`SingleNet`, `ScoopDumpNet` and their losses) and
    `value.rs` (`ValueNet`, `value_loss`) build in burn, so that `scoopnet bench
    --compare-torch` can state burn's speed as a ratio to PyTorch on the same network and
    shape (`--net single|scoop-dump|value`, default scoop-dump). For the scoop & dump-net:

    - inference: samples/s of one forward pass over `--batch-infer` candidate action maps from
      one shared `[1, 1, H, W]` state, under `torch.inference_mode()`. As in
      `ScoopDumpNet::forward`, the scoop half's state branch runs once on the batch-1 state and
      its features are expanded to the batch; the dump half's state branch runs on the full
      batch (its input depends on each candidate's predicted scoop).
    - training: seconds per Adam step (lr 5e-4) at `--batch-train`, forward + backward +
      optimiser step, with the loss of `scoop_dump_loss`:
      mse((next - next_target) / 50) + mse((after_scoop - scoop_target) / 50).

    Only the net is timed: the burn numbers from `scoopnet bench` also include building the
    action maps and converting outputs back to height-maps (small next to the convs).

The network (mirrors layers.rs + dynamics.rs)
    A "half": state branch (`branch_depth` conv 3x3 "same" + ReLU, state_channels -> C),
    action branch (`branch_depth` conv 3x3 + ReLU, 6 -> C), concat along channels (2C),
    trunk (`trunk_depth` conv 3x3 + ReLU, 2C -> C then C -> C), head conv 1x1 C -> 1.
    Scoop half: state has 1 channel, divided by HEIGHT_SCALE_MM = 50;
        scoop_change = scoop(state, actions); after_scoop = (state + scoop_change) * 50.
    Dump half: state input [state + scoop_change.detach(), mass] (2 channels), where
        mass = sum_{H,W}(scoop_change.detach()) / (H*W), tiled to [B, 1, H, W];
        dump_change = dump(that, actions); next = (state + scoop_change.detach() + dump_change) * 50.

How to run
    python server/models/bench/torch_reference.py                     # paper preset, 48 x 64
    python server/models/bench/torch_reference.py --channels 16 --trunk-depth 6   # CPU preset
    python server/models/bench/torch_reference.py --height 24 --width 32 --channels-last
    Needs a CPU PyTorch 2.x (any wheel works; CUDA is not used). Prints one JSON object.
    Setup used for the README's figures (PyPI only has the CUDA build for Linux; its import
    needs the CUDA libraries even on CPU, so `--no-deps` does not work; about 5.4 GB):
        python3 -m venv ~/.cache/scoopnet-tools/torch-venv
        ~/.cache/scoopnet-tools/torch-venv/bin/pip install torch==2.15.0
    Flags: --net (scoop-dump) --channels (32) --branch-depth (3) --trunk-depth (10) --height
    (48) --width (64) --batch-infer (64; a comma list measures each) --batch-train (16)
    --threads (2) --channels-last --rounds (20, timed inference passes) --train-rounds (5,
    timed Adam steps) --warmup (2) --seed (0). `make torch-venv` installs the venv.
"""

import argparse
import json
import os
import platform
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

HEIGHT_SCALE_MM = 50.0
ACTION_CHANNELS = 6


class ConvStack(nn.Module):
    """`depth` convs 3x3 ("same" padding), each followed by ReLU (layers.rs `ConvStack`)."""

    def __init__(self, in_channels: int, channels: int, depth: int):
        super().__init__()
        self.convs = nn.ModuleList(
            nn.Conv2d(in_channels if k == 0 else channels, channels, 3, padding=1)
            for k in range(depth)
        )

    def forward(self, x):
        for conv in self.convs:
            x = F.relu(conv(x))
        return x


class DynamicsHalf(nn.Module):
    """State branch + action branch, concatenated, trunk, 1x1 head (layers.rs `DynamicsHalf`)."""

    def __init__(self, channels: int, branch_depth: int, trunk_depth: int, state_channels: int):
        super().__init__()
        c = channels
        self.state_branch = ConvStack(state_channels, c, branch_depth)
        self.action_branch = ConvStack(ACTION_CHANNELS, c, branch_depth)
        self.trunk = ConvStack(2 * c, c, trunk_depth)
        self.head = nn.Conv2d(c, 1, 1)

    def state_features(self, state):
        return self.state_branch(state)

    def forward_with_features(self, features, actions):
        batch, _, h, w = actions.shape
        if features.shape[0] != batch:  # a batch of 1 is broadcast, as in burn's `expand`
            features = features.expand(batch, -1, h, w)
        action_features = self.action_branch(actions)  # [B, C, H, W]
        x = torch.cat([features, action_features], dim=1)  # [B, 2C, H, W]
        return self.head(self.trunk(x))  # [B, 1, H, W]

    def forward(self, state, actions):
        return self.forward_with_features(self.state_features(state), actions)


class ScoopDumpNet(nn.Module):
    """dynamics.rs `ScoopDumpNet`."""

    def __init__(self, channels: int, branch_depth: int, trunk_depth: int):
        super().__init__()
        self.scoop = DynamicsHalf(channels, branch_depth, trunk_depth, 1)
        self.dump = DynamicsHalf(channels, branch_depth, trunk_depth, 2)

    def forward(self, state_mm, actions):
        """state_mm [B or 1, 1, H, W] mm, actions [B, 6, H, W] -> (after_scoop, next) in mm."""
        batch, _, h, w = actions.shape
        state = state_mm / HEIGHT_SCALE_MM
        features = self.scoop.state_features(state)  # once on a batch-1 state
        scoop_change = self.scoop.forward_with_features(features, actions)
        state = state.expand(batch, 1, h, w)
        after_scoop = (state + scoop_change) * HEIGHT_SCALE_MM
        scoop_change = scoop_change.detach()
        mass = (scoop_change.sum(dim=(2, 3), keepdim=True) / (h * w)).expand(batch, 1, h, w)
        dump_input = torch.cat([state + scoop_change, mass], dim=1)  # [B, 2, H, W]
        dump_change = self.dump(dump_input, actions)
        next_mm = (state + scoop_change + dump_change) * HEIGHT_SCALE_MM
        return after_scoop, next_mm


class SingleNet(nn.Module):
    """dynamics.rs `SingleNet`: one half, state in, next state out (mm)."""

    def __init__(self, channels: int, branch_depth: int, trunk_depth: int):
        super().__init__()
        self.dynamics = DynamicsHalf(channels, branch_depth, trunk_depth, 1)

    def forward(self, state_mm, actions):
        batch, _, h, w = actions.shape
        features = self.dynamics.state_features(state_mm / HEIGHT_SCALE_MM)
        change = self.dynamics.forward_with_features(features, actions) * HEIGHT_SCALE_MM
        return state_mm.expand(batch, 1, h, w) + change


class ValueNet(nn.Module):
    """value.rs `ValueNet`: state, goal and action branches, a trunk, two conv + 4x4
    average-pool stages of 16 channels, one linear layer to the predicted change in error."""

    def __init__(self, channels: int, branch_depth: int, trunk_depth: int, height: int, width: int):
        super().__init__()
        c = channels
        self.state_branch = ConvStack(1, c, branch_depth)
        self.goal_branch = ConvStack(1, c, branch_depth)
        self.action_branch = ConvStack(ACTION_CHANNELS, c, branch_depth)
        self.trunk = ConvStack(3 * c, c, trunk_depth)
        self.conv_a = nn.Conv2d(c, 16, 3, padding=1)
        self.conv_b = nn.Conv2d(16, 16, 3, padding=1)
        self.fc = nn.Linear(16 * (height // 16) * (width // 16), 1)

    def forward(self, state_mm, goal_mm, actions):
        batch, _, h, w = actions.shape
        s = self.state_branch(state_mm / HEIGHT_SCALE_MM).expand(batch, -1, h, w)
        g = self.goal_branch(goal_mm / HEIGHT_SCALE_MM).expand(batch, -1, h, w)
        a = self.action_branch(actions)
        x = self.trunk(torch.cat([s, g, a], dim=1))
        x = F.avg_pool2d(F.relu(self.conv_a(x)), 4)
        x = F.avg_pool2d(F.relu(self.conv_b(x)), 4)
        return self.fc(x.flatten(1))


def mse(prediction, target):
    return ((prediction - target) / HEIGHT_SCALE_MM).pow(2).mean()


def scoop_dump_loss(net, state_mm, actions, next_mm, after_scoop_mm):
    after_scoop, next_pred = net(state_mm, actions)
    return mse(next_pred, next_mm) + mse(after_scoop, after_scoop_mm)


def timed(rounds: int, warmup: int, f):
    """Mean and min seconds per call of `f` over `rounds` calls after `warmup` untimed ones."""
    for _ in range(warmup):
        f()
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        f()
        times.append(time.perf_counter() - start)
    return sum(times) / len(times), min(times)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--net", choices=["single", "scoop-dump", "value"], default="scoop-dump")
    p.add_argument("--channels", type=int, default=32)
    p.add_argument("--branch-depth", type=int, default=3)
    p.add_argument("--trunk-depth", type=int, default=10)
    p.add_argument("--height", type=int, default=48)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--batch-infer", default="64", help="one batch size, or a comma list")
    p.add_argument("--batch-train", default="16", help="one batch size, or a comma list")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--channels-last", action="store_true", help="use torch.channels_last")
    p.add_argument("--rounds", type=int, default=20, help="timed inference passes")
    p.add_argument("--train-rounds", type=int, default=5, help="timed Adam steps")
    p.add_argument("--warmup", type=int, default=2, help="untimed passes/steps before each")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    fmt = torch.channels_last if args.channels_last else torch.contiguous_format
    h, w = args.height, args.width
    load_before = os.getloadavg()

    def data(*shape, scale=1.0):
        return (torch.rand(*shape) * scale).contiguous(memory_format=fmt)

    def make():
        if args.net == "single":
            net = SingleNet(args.channels, args.branch_depth, args.trunk_depth)
        elif args.net == "value":
            net = ValueNet(args.channels, args.branch_depth, args.trunk_depth, h, w)
        else:
            net = ScoopDumpNet(args.channels, args.branch_depth, args.trunk_depth)
        return net.to(memory_format=fmt)

    # Inference: one shared [1, 1, H, W] state (and goal), a batch of candidate action maps.
    net = make()
    net.eval()
    params = sum(t.numel() for t in net.parameters())
    state = data(1, 1, h, w, scale=40.0)
    goal = data(1, 1, h, w, scale=40.0)
    batches = [int(b) for b in str(args.batch_infer).split(",")]
    infer = {}
    for batch in batches:
        actions = data(batch, ACTION_CHANNELS, h, w)

        def forward():
            with torch.inference_mode():
                if args.net == "value":
                    return net(state, goal, actions)
                return net(state, actions)

        mean_s, min_s = timed(args.rounds, args.warmup, forward)
        infer[str(batch)] = {
            "batch_s": round(mean_s, 5),
            "batch_min_s": round(min_s, 5),
            "samples_per_s": round(batch / mean_s, 2),
        }
    infer_s = infer[str(batches[0])]["batch_s"]
    infer_min_s = infer[str(batches[0])]["batch_min_s"]

    # Training: batch states, Adam lr 5e-4 on the net's loss, at each training batch size.
    train_batches = [int(b) for b in str(args.batch_train).split(",")]
    train = {}
    for batch in train_batches:
        net = make()
        net.train()
        optim = torch.optim.Adam(net.parameters(), lr=5e-4)
        s = data(batch, 1, h, w, scale=40.0)
        t = data(batch, 1, h, w, scale=40.0)
        a = data(batch, ACTION_CHANNELS, h, w)
        change = torch.zeros(batch, 1)

        def loss():
            if args.net == "single":
                return mse(net(s, a), t)
            if args.net == "value":
                return (net(s, t, a) - change).pow(2).mean()
            return scoop_dump_loss(net, s, a, t, s)

        def step():
            optim.zero_grad(set_to_none=True)
            value = loss()
            value.backward()
            optim.step()
            return value

        mean_s, min_s = timed(args.train_rounds, args.warmup, step)
        train[str(batch)] = {
            "step_s": round(mean_s, 5),
            "step_min_s": round(min_s, 5),
            "samples_per_s": round(batch / mean_s, 2),
        }
    train_s = train[str(train_batches[0])]["step_s"]
    train_min_s = train[str(train_batches[0])]["step_min_s"]

    print(
        json.dumps(
            {
                "torch_version": torch.__version__,
                "python": platform.python_version(),
                "threads": torch.get_num_threads(),
                "mkldnn": torch.backends.mkldnn.is_available(),
                "channels_last": args.channels_last,
                "net": args.net,
                "config": {
                    "channels": args.channels,
                    "branch_depth": args.branch_depth,
                    "trunk_depth": args.trunk_depth,
                    "height": h,
                    "width": w,
                    "batch_infer": batches,
                    "batch_train": train_batches,
                },
                "params": params,
                "rounds": args.rounds,
                "train_rounds": args.train_rounds,
                "warmup": args.warmup,
                "infer_batch_s": round(infer_s, 5),
                "infer_batch_min_s": round(infer_min_s, 5),
                "infer_samples_per_s": round(batches[0] / infer_s, 2),
                "infer": infer,
                "train_step_s": round(train_s, 5),
                "train_step_min_s": round(train_min_s, 5),
                "train_samples_per_s": round(train_batches[0] / train_s, 2),
                "train": train,
                "loadavg_before": [round(x, 2) for x in load_before],
                "loadavg_after": [round(x, 2) for x in os.getloadavg()],
            }
        )
    )


if __name__ == "__main__":
    main()
