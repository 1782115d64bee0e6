#!/usr/bin/env python3
"""PyTorch reference for `neft bench model`: the same three networks (History
Repeats Itself and its 3-window `stack` and `attend` fusions) written the way a
PyTorch user would, timed on the same workloads.

Training: batch of random-walk windows, forward + backward + global-norm
clipping (1.0) + Adam (lr 1e-5); median of the timed steps after warm-up.
Prediction: batch 1 in eval mode under inference_mode; median and p90.

Configurations (`--configs`): `eager` (f32), `eager-bf16` (eager under
`torch.autocast("cpu", dtype=torch.bfloat16)`: bf16 matrix products, on
oneDNN's AMX kernels where the CPU has them), `compile` (`torch.compile`,
inductor, f32) and `compile-bf16` (both). Compilation happens in the warm-up
steps and predictions, which are not timed.

Prints one JSON object on stdout; progress and errors go to stderr.
"""

import argparse
import json
import math
import sys
import time

# Parameter counts of the Rust networks; the script refuses to time anything else.
EXPECTED_PARAMETERS = {"1w": 3_415_952, "3w-stack": 6_011_600, "3w-attend": 3_415_955}

FEATURES = 66  # 22 joints × xyz
HISTORY = 50
FUTURE = 10
KERNEL = 10  # M: query frames
DCT_N = 20
CONV_CHANNELS = 256
HIDDEN = 256
STAGES = 12
DROPOUT = 0.3
TAU = 1.0
SHIFT = 40  # window i starts i·40 frames earlier (period 40, offset 0)


CONFIGS = ("eager", "eager-bf16", "compile", "compile-bf16")


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="1w,3w-stack,3w-attend")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--predictions", type=int, default=50)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--configs", default="eager")
    a = p.parse_args(argv)
    configs = [c.strip() for c in a.configs.split(",") if c.strip()]
    bad = [c for c in configs if c not in CONFIGS]
    if not configs or bad:
        p.error(
            f"--configs: unknown configuration(s) {', '.join(bad) or '(none given)'} "
            f"(expected a comma-separated subset of {','.join(CONFIGS)})"
        )
    a.configs = configs
    models = [m.strip() for m in a.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in EXPECTED_PARAMETERS]
    if not models or unknown:
        p.error(
            f"--models: unknown model(s) {', '.join(unknown) or '(none given)'} "
            f"(expected a comma-separated subset of {','.join(EXPECTED_PARAMETERS)})"
        )
    for name in ("steps", "predictions", "threads"):
        if getattr(a, name) < 1:
            p.error(f"--{name} must be >= 1")
    if a.warmup < 0:
        p.error("--warmup must be >= 0")
    if a.batch < 2:
        # Batch norm in training mode needs more than one sample.
        p.error("--batch must be >= 2")
    a.models = models
    return a


def build(torch):
    nn = torch.nn

    def dct_matrix(n):
        """Orthonormal DCT-II: D[k, i] = w_k cos(π (i + ½) k / n)."""
        d = torch.empty(n, n, dtype=torch.float64)
        for k in range(n):
            w = math.sqrt((1.0 if k == 0 else 2.0) / n)
            for i in range(n):
                d[k, i] = w * math.cos(math.pi * (i + 0.5) * k / n)
        return d

    class GraphConv(nn.Module):
        """X·W, then A·, plus bias; A a learnable nodes × nodes matrix."""

        def __init__(self, fin, fout, nodes):
            super().__init__()
            s = 1.0 / math.sqrt(fout)
            self.weight = nn.Parameter(torch.empty(fin, fout).uniform_(-s, s))
            self.att = nn.Parameter(torch.empty(nodes, nodes).uniform_(-s, s))
            self.bias = nn.Parameter(torch.empty(fout).uniform_(-s, s))

        def forward(self, x):  # x: [B, nodes, fin]
            return torch.matmul(self.att, torch.matmul(x, self.weight)) + self.bias

    class GCBlock(nn.Module):
        def __init__(self, f, nodes, p):
            super().__init__()
            self.gc1 = GraphConv(f, f, nodes)
            self.bn1 = nn.BatchNorm1d(nodes * f)
            self.gc2 = GraphConv(f, f, nodes)
            self.bn2 = nn.BatchNorm1d(nodes * f)
            self.do = nn.Dropout(p)

        def forward(self, x):
            b, n, f = x.shape
            y = self.gc1(x)
            y = self.do(torch.tanh(self.bn1(y.reshape(b, -1)).reshape(b, n, f)))
            y = self.gc2(y)
            y = self.do(torch.tanh(self.bn2(y.reshape(b, -1)).reshape(b, n, f)))
            return y + x

    class GCN(nn.Module):
        def __init__(self, fin, hidden, nodes, stages, p):
            super().__init__()
            self.gc_in = GraphConv(fin, hidden, nodes)
            self.bn_in = nn.BatchNorm1d(nodes * hidden)
            self.blocks = nn.ModuleList(GCBlock(hidden, nodes, p) for _ in range(stages))
            self.gc_out = GraphConv(hidden, fin, nodes)
            self.do = nn.Dropout(p)

        def forward(self, x):  # [B, nodes, fin]
            b, n, _ = x.shape
            y = self.gc_in(x)
            y = self.do(torch.tanh(self.bn_in(y.reshape(b, -1)).reshape(b, n, -1)))
            for blk in self.blocks:
                y = blk(y)
            return self.gc_out(y) + x

    def conv_stack(c_in, c):
        return nn.Sequential(
            nn.Conv1d(c_in, c, kernel_size=6, bias=False),
            nn.ReLU(),
            nn.Conv1d(c, c, kernel_size=5, bias=False),
            nn.ReLU(),
        )

    class Net(nn.Module):
        def __init__(self, windows, fusion):
            super().__init__()
            self.windows, self.fusion = windows, fusion
            self.nodes = FEATURES * windows if (windows > 1 and fusion == "stack") else FEATURES
            self.key = conv_stack(FEATURES, CONV_CHANNELS)
            self.query = conv_stack(FEATURES, CONV_CHANNELS)
            self.gcn = GCN(2 * DCT_N, HIDDEN, self.nodes, STAGES, DROPOUT)
            if windows > 1 and fusion == "attend":
                self.alpha = nn.Parameter(torch.zeros(windows))
            t = KERNEL + FUTURE
            full = dct_matrix(t).float()
            self.register_buffer("dct", full[:DCT_N].clone(), persistent=False)
            # Inverse of the orthonormal DCT = its transpose.
            self.register_buffer("idct", full[:DCT_N].t().contiguous(), persistent=False)
            self.subseq = t
            self.positions = HISTORY - KERNEL - FUTURE + 1

        def prepared(self, windows):
            ws = [w[:, :HISTORY] for w in windows]
            if self.fusion != "stack" or len(ws) == 1:
                return ws
            out = [ws[0]]
            with torch.no_grad():
                for i in range(1, len(ws)):
                    dist = (ws[i] - ws[i - 1]).norm(dim=2, keepdim=True)
                    weight = max(0.95 - 0.15 * (i - 1), 0.05)
                    out.append(ws[i] * torch.exp(-dist / TAU) * weight)
            return out

        def query_of(self, x):  # [B, 1, C]
            q = x[:, HISTORY - KERNEL :].transpose(1, 2)
            return self.query(q).transpose(1, 2)

        def attend(self, x, q):
            """Weighted sum over the sliding sub-sequences' DCTs: [B, dct_n, 66]."""
            b = x.shape[0]
            k = self.key(x[:, : HISTORY - FUTURE].transpose(1, 2))  # [B, C, P]
            score = torch.matmul(q, k) + 1e-15  # [B, 1, P]
            att = score / score.sum(dim=2, keepdim=True)
            idx = torch.arange(self.positions).unsqueeze(1) + torch.arange(self.subseq)
            subs = x[:, idx]  # [B, P, T, 66]
            vals = torch.matmul(self.dct, subs.reshape(b * self.positions, self.subseq, -1))
            vals = vals.reshape(b, self.positions, -1)  # [B, P, dct_n·66]
            return torch.matmul(att, vals).reshape(b, DCT_N, FEATURES)

        def dct_last(self, x):
            last = x[:, -1:].expand(-1, FUTURE, -1)
            return torch.matmul(self.dct, torch.cat([x[:, -KERNEL:], last], dim=1))

        def forward(self, windows):
            ws = self.prepared(windows)
            if self.fusion == "stack" or self.windows == 1:
                blocks = [
                    torch.cat([self.dct_last(x), self.attend(x, self.query_of(x))], dim=1)
                    for x in ws
                ]
                inp = torch.cat(blocks, dim=2)  # [B, 40, nodes]: window 0's first
            else:
                q = self.query_of(ws[0])
                alpha = torch.softmax(self.alpha, dim=0)
                mixed = sum(alpha[i] * self.attend(x, q) for i, x in enumerate(ws))
                inp = torch.cat([self.dct_last(ws[0]), mixed], dim=1)
            out = self.gcn(inp.transpose(1, 2))  # [B, nodes, 40]
            coefs = out[:, :FEATURES, :DCT_N].transpose(1, 2)  # [B, dct_n, 66]
            return torch.matmul(self.idct, coefs)  # [B, M + future, 66]

    return Net


def mpjpe(pred, target):
    b, t, f = pred.shape
    return (pred - target).reshape(b, t, f // 3, 3).norm(dim=3).mean()


def percentile(sorted_vals, q):
    return sorted_vals[round((len(sorted_vals) - 1) * q)]


def random_walk(torch, frames, seed):
    g = torch.Generator().manual_seed(seed)
    steps = (torch.rand(frames, FEATURES, generator=g) - 0.5) * 20.0
    steps[0] = 0.0
    return steps.cumsum(dim=0)


def bench_model(torch, Net, name, config, a):
    windows = 3 if name.startswith("3w") else 1
    fusion = "attend" if name.endswith("attend") else "stack"
    torch.manual_seed(1)
    net = Net(windows, fusion)
    params = sum(p.numel() for p in net.parameters())
    if params != EXPECTED_PARAMETERS[name]:
        raise SystemExit(
            f"error: {name}: {params} parameters, the Rust model has {EXPECTED_PARAMETERS[name]}"
        )
    back = (windows - 1) * SHIFT
    seqs = [random_walk(torch, 400, k) for k in range(2)]
    starts = [(i % 2, back + 7 * i) for i in range(a.batch)]
    if max(s for _, s in starts) + HISTORY + FUTURE > 400:
        raise SystemExit(f"error: --batch {a.batch} is too large for the 400-frame sequences")
    opt = torch.optim.Adam(net.parameters(), lr=1e-5, weight_decay=0.0)
    bf16 = config.endswith("-bf16")
    run = torch.compile(net) if config.startswith("compile") else net
    # Enough warm-up to compile both the training and the evaluation graphs.
    warmup = max(a.warmup, 3) if config.startswith("compile") else a.warmup

    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)

    def gather():
        wins = [
            torch.stack([seqs[s][st - i * SHIFT : st - i * SHIFT + HISTORY] for s, st in starts])
            for i in range(windows)
        ]
        target = torch.stack(
            [seqs[s][st + HISTORY - KERNEL : st + HISTORY + FUTURE] for s, st in starts]
        )
        return wins, target

    net.train()
    times = []
    for step in range(warmup + a.steps):
        t0 = time.perf_counter()
        wins, target = gather()
        with autocast():
            pred = run(wins)
        # The loss in f32, as autocast leaves it.
        loss = mpjpe(pred.float(), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        if step >= warmup:
            times.append(time.perf_counter() - t0)
    times.sort()
    train_sps = a.batch / percentile(times, 0.5)

    net.eval()
    hist = random_walk(torch, HISTORY + back, 7).numpy()
    lat = []
    with torch.inference_mode(), autocast():
        for i in range(a.predictions + 5):
            t0 = time.perf_counter()
            h = torch.from_numpy(hist)
            wins = [
                h[len(hist) - HISTORY - k * SHIFT : len(hist) - k * SHIFT].unsqueeze(0)
                for k in range(windows)
            ]
            future = run(wins)[0, KERNEL:].float().numpy()
            if i >= 5:
                lat.append((time.perf_counter() - t0) * 1e3)
            assert future.shape == (FUTURE, FEATURES)
    lat.sort()
    row = {
        "name": name,
        "config": config,
        "parameters": params,
        "train_samples_per_s": train_sps,
        "predict_median_ms": percentile(lat, 0.5),
        "predict_p90_ms": percentile(lat, 0.9),
    }
    log(
        f"{name} {config}: {params} parameters, {train_sps:.1f} samples/s, "
        f"predict median {row['predict_median_ms']:.2f} ms, p90 {row['predict_p90_ms']:.2f} ms"
    )
    return row


def main(argv):
    a = parse_args(argv)
    try:
        import torch
    except ImportError as e:
        raise SystemExit(f"error: cannot import torch ({e}); install torch==2.15.0 into this Python")
    torch.set_num_threads(a.threads)
    torch.set_default_dtype(torch.float32)
    Net = build(torch)
    rows = [bench_model(torch, Net, name, c, a) for name in a.models for c in a.configs]
    print(json.dumps({"torch_version": torch.__version__, "threads": a.threads, "models": rows}))


if __name__ == "__main__":
    main(sys.argv[1:])
