#!/usr/bin/env python3
"""The PyTorch peer of `tjy segment infer`: a RandLA-Net (Hu et al., CVPR 2020) of the
published size, run over the same cloud the same way, for points per second beside ours.

The network is RandLA-Net as its paper describes it (written here from that description):
FC to 8, four encoder stages of the dilated residual block (two rounds of local spatial
encoding + attentive pooling, k = 16) with random sampling by 4 after each
(d_out 16, 64, 128, 256), a shared MLP at the bottom, four decoder stages of nearest-
neighbour upsampling + skip concatenation + shared MLP, and the FC 64, 32, classes head
with dropout. Untrained weights: only speed is measured (the work does not depend on
the values), with batch norm in inference mode.

The work per run is ours: the cloud is covered by crops of `--points` points (each the
nearest points to a seed; seeds drawn from the points not yet covered, as many crops as
our run made, `--crops`), and each crop gets its neighbour pyramid (KNN at every level,
pooling and upsampling indices) and a forward pass. The time covers all of it, from the
loaded cloud to a label per point (a point's label from the crop that covered it last).

    python scripts/bench_randla_torch.py --in CLOUD.ply --crops C [--threads 2] [--compile]

prints one JSON line: points, crops, parameters, seconds, points/s, the split (crop
selection, neighbour pyramid, network) and the network-only rate, peak RSS.
"""

import argparse
import json
import resource
import sys
import time

import numpy as np
import torch
import torch.nn as nn


def read_ply_xyz(path):
    """x, y, z of a binary little-endian PLY's vertices (any other columns skipped)."""
    sizes = {"double": "<f8", "float": "<f4", "uchar": "u1", "char": "i1", "ushort": "<u2",
             "short": "<i2", "uint": "<u4", "int": "<i4", "float32": "<f4", "float64": "<f8",
             "uint8": "u1", "uint16": "<u2", "uint32": "<u4", "int32": "<i4"}
    with open(path, "rb") as f:
        props, n = [], 0
        if f.readline().strip() != b"ply":
            sys.exit(f"{path}: not a PLY file")
        while True:
            line = f.readline().decode("ascii", "replace").strip()
            if line.startswith("format") and "binary_little_endian" not in line:
                sys.exit(f"{path}: only binary_little_endian PLY is read here ({line})")
            if line.startswith("element vertex"):
                n = int(line.split()[2])
            elif line.startswith("property"):
                _, t, name = line.split()
                props.append((name, sizes[t]))
            elif line == "end_header":
                break
        dt = np.dtype(props)
        v = np.frombuffer(f.read(n * dt.itemsize), dtype=dt, count=n)
    return np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)


class Mlp(nn.Module):
    """Linear + batch norm + leaky ReLU over the last axis (a 1x1 convolution)."""

    def __init__(self, d_in, d_out, act=True):
        super().__init__()
        self.lin = nn.Linear(d_in, d_out, bias=False)
        self.bn = nn.BatchNorm1d(d_out)
        self.act = act

    def forward(self, x):
        shape = x.shape
        y = self.bn(self.lin(x.reshape(-1, shape[-1])))
        y = y.reshape(*shape[:-1], -1)
        return nn.functional.leaky_relu(y, 0.2) if self.act else y


def gather(x, idx):
    """x [B, n, C], idx [B, m, k] -> [B, m, k, C]."""
    b, m, k = idx.shape
    c = x.shape[-1]
    flat = idx.reshape(b, m * k, 1).expand(-1, -1, c)
    return torch.gather(x, 1, flat).reshape(b, m, k, c)


class LocSE(nn.Module):
    """Local spatial encoding: [p_i, p_j, p_i - p_j, |p_i - p_j|] -> MLP, beside f_j."""

    def __init__(self, d):
        super().__init__()
        self.mlp = Mlp(10, d)

    def forward(self, xyz, feat, nb):
        pj = gather(xyz, nb)
        pi = xyz.unsqueeze(2).expand_as(pj)
        diff = pi - pj
        dist = diff.norm(dim=-1, keepdim=True)
        r = self.mlp(torch.cat([pi, pj, diff, dist], -1))
        return torch.cat([r, gather(feat, nb)], -1)


class AttPool(nn.Module):
    """Attentive pooling: per-channel softmax scores over the neighbours, sum, MLP."""

    def __init__(self, d_in, d_out):
        super().__init__()
        self.score = nn.Linear(d_in, d_in, bias=False)
        self.mlp = Mlp(d_in, d_out)

    def forward(self, f):
        s = torch.softmax(self.score(f), dim=2)
        return self.mlp((f * s).sum(2))


class DilatedRes(nn.Module):
    def __init__(self, d_in, d_out):
        super().__init__()
        self.mlp1 = Mlp(d_in, d_out // 2)
        self.lse1 = LocSE(d_out // 2)
        self.pool1 = AttPool(d_out, d_out // 2)
        self.lse2 = LocSE(d_out // 2)
        self.pool2 = AttPool(d_out, d_out)
        self.mlp2 = Mlp(d_out, 2 * d_out, act=False)
        self.short = Mlp(d_in, 2 * d_out, act=False)

    def forward(self, xyz, f, nb):
        x = self.mlp1(f)
        x = self.pool1(self.lse1(xyz, x, nb))
        x = self.pool2(self.lse2(xyz, x, nb))
        return nn.functional.leaky_relu(self.mlp2(x) + self.short(f), 0.2)


class RandLA(nn.Module):
    def __init__(self, d_in=4, classes=7, dims=(16, 64, 128, 256)):
        super().__init__()
        self.fc0 = Mlp(d_in, 8)
        self.enc = nn.ModuleList()
        d = 8
        skips = []
        for do in dims:
            self.enc.append(DilatedRes(d, do))
            d = 2 * do
            skips.append(d)
        self.bottom = Mlp(d, d)
        self.dec = nn.ModuleList()
        # Up from the coarsest level to the finest, each stage with the skip of its level
        # (level 0: the FC's 8 features; level l: stage l-1's pooled output).
        skip_dims = [8] + skips[:-1]
        for l in reversed(range(len(dims))):
            do = skip_dims[l] if l > 0 else skip_dims[1]
            self.dec.append(Mlp(d + skip_dims[l], do))
            d = do
        self.head = nn.Sequential(Mlp(d, 64), Mlp(64, 32), nn.Dropout(0.5), nn.Linear(32, classes))

    def forward(self, feat, xyz, nbs, pools, ups):
        """feat [B, N, d_in]; xyz: per level [B, n_l, 3]; nbs: per level [B, n_l, k];
        pools: level l -> l+1 [B, n_{l+1}, k] into level l; ups: level l+1 -> l [B, n_l, 1]."""
        f = self.fc0(feat)
        skips = [f]
        for l, blk in enumerate(self.enc):
            f = blk(xyz[l], f, nbs[l])
            f = gather(f, pools[l]).max(2).values  # to level l + 1
            skips.append(f)
        f = self.bottom(f)
        for j, m in enumerate(self.dec):
            l = len(self.enc) - 1 - j  # to level l
            up = gather(f, ups[l]).squeeze(2)
            f = m(torch.cat([up, skips[l]], -1))
        return self.head(f)


def knn(q, p, k):
    """Indices [B, m, k] of the k nearest of p [B, n, 3] to each of q [B, m, 3]."""
    return torch.cdist(q, p).topk(k, dim=-1, largest=False).indices


def knn_tree(q, p, k, workers):
    """As `knn`, with a scipy kd-tree per sample (RandLA-Net's own pipeline uses a
    kd-tree, nanoflann, for its neighbour indices)."""
    out = []
    for qb, pb in zip(q.numpy(), p.numpy()):
        _, i = cKDTree(pb).query(qb, k=k, workers=workers)
        out.append(i.reshape(len(qb), k))
    return torch.from_numpy(np.stack(out)).long()


def pyramid(xyz, stages, ratio, k, nn_fn):
    """The levels of a batch whose rows are random-permuted: level l is the first
    N / ratio^l points."""
    n = xyz.shape[1]
    levels = [xyz[:, : n // ratio**l] for l in range(stages + 1)]
    nbs = [nn_fn(levels[l], levels[l], k) for l in range(stages)]
    pools = [nn_fn(levels[l + 1], levels[l], k) for l in range(stages)]
    ups = [nn_fn(levels[l], levels[l + 1], 1) for l in range(stages)]
    return levels, nbs, pools, ups


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--in", dest="input", required=True, help="the cloud (binary PLY)")
    ap.add_argument("--crops", type=int, required=True, help="crops to run (our run's count)")
    ap.add_argument("--points", type=int, default=4096, help="points per crop")
    ap.add_argument("--batch", type=int, default=8, help="crops per forward pass")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--compile", action="store_true", help="torch.compile the network")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--knn", choices=["kdtree", "brute"], default="kdtree",
                    help="neighbour search: scipy kd-tree (default) or torch cdist + topk")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    pts = read_ply_xyz(a.input)
    if a.knn == "kdtree":
        global cKDTree
        from scipy.spatial import cKDTree

        def nn_fn(q, p, k):
            return knn_tree(q, p, k, a.threads)
    else:
        nn_fn = knn
    n_pts = len(pts)
    net = RandLA().eval()
    params = sum(p.numel() for p in net.parameters())
    run = torch.compile(net) if a.compile else net
    all_xyz = torch.from_numpy(pts.astype(np.float32))
    labels = np.full(n_pts, 255, np.uint8)
    uncovered = np.ones(n_pts, bool)

    def crops_of(count):
        out = []
        for _ in range(count):
            free = np.flatnonzero(uncovered)
            seed = free[rng.integers(len(free))] if len(free) else rng.integers(n_pts)
            d = (all_xyz - all_xyz[seed]).square().sum(1)
            idx = d.topk(min(a.points, n_pts), largest=False).indices.numpy()
            uncovered[idx] = False
            out.append(idx[rng.permutation(len(idx))])
        return out

    split = {"crops_s": 0.0, "pyramid_s": 0.0, "network_s": 0.0}

    def forward(batch):
        t = time.perf_counter()
        idx = np.stack(batch)
        xyz = all_xyz[torch.from_numpy(idx)]
        xyz = xyz - xyz.mean(1, keepdim=True)
        feat = torch.cat([xyz, torch.ones_like(xyz[..., :1])], -1)
        levels, nbs, pools, ups = pyramid(xyz, 4, 4, 16, nn_fn)
        split["pyramid_s"] += time.perf_counter() - t
        t = time.perf_counter()
        with torch.inference_mode():
            logits = run(feat, levels, nbs, pools, ups)
        split["network_s"] += time.perf_counter() - t
        lab = logits.argmax(-1).numpy().astype(np.uint8)
        for row, lb in zip(idx, lab):
            labels[row] = lb

    # One warm-up batch (allocator, and the compile when asked) outside the timing.
    warm = crops_of(a.batch)
    uncovered[:] = True
    t0 = time.perf_counter()
    forward(warm)
    warm_s = time.perf_counter() - t0
    labels[:] = 255
    for k in split:
        split[k] = 0.0
    t0 = time.perf_counter()
    done = 0
    while done < a.crops:
        t = time.perf_counter()
        b = crops_of(min(a.batch, a.crops - done))
        split["crops_s"] += time.perf_counter() - t
        forward(b)
        done += len(b)
    secs = time.perf_counter() - t0
    print(json.dumps({
        "peer": "pytorch-randla-net",
        "torch": torch.__version__,
        "compiled": a.compile,
        "threads": a.threads,
        "knn": a.knn,
        "points": n_pts,
        "crops": a.crops,
        "points_per_crop": a.points,
        "parameters": params,
        "labelled": int((labels != 255).sum()),
        "warmup_s": round(warm_s, 3),
        "seconds": round(secs, 3),
        "points_per_s": round(n_pts / secs, 1),
        **{k: round(v, 3) for k, v in split.items()},
        "network_points_per_s": round(n_pts / split["network_s"], 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }))


if __name__ == "__main__":
    main()
