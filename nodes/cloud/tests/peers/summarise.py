"""Independent reader for nodes/cloud/tests/files.rs: prints one JSON object per file
with the point count, per-column sums and a few sample points, computed with laspy (LAS/LAZ)
or numpy (.npy, .bin, PCD incl. a pure-Python LZF decoder for binary_compressed)."""
import json
import struct
import sys

import numpy as np


def samples(xyz):
    n = len(xyz)
    idx = sorted({0, n // 2, n - 1}) if n else []
    return [[i] + [float(v) if np.isfinite(v) else None for v in xyz[i]] for i in idx]


def out(path, n, xyz, sums, header_count=None, hist=None):
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    print(json.dumps({"path": path, "n": int(n), "header_count": header_count,
                      "xyz_sum": [float(np.nansum(xyz[:, k])) for k in range(3)],
                      "samples": samples(xyz), "sums": sums, "class_hist": hist}))


def las(path):
    import laspy
    f = laspy.read(path)
    n = len(f.points)
    xyz = np.stack([np.asarray(f.x), np.asarray(f.y), np.asarray(f.z)], axis=1)
    dims = set(f.point_format.dimension_names)
    sums = {"intensity": float(np.sum(np.asarray(f.intensity, dtype=np.float64))),
            "return_number": float(np.sum(np.asarray(f.return_number, dtype=np.float64))),
            "number_of_returns": float(np.sum(np.asarray(f.number_of_returns, dtype=np.float64))),
            "point_source_id": float(np.sum(np.asarray(f.point_source_id, dtype=np.float64))),
            "user_data": float(np.sum(np.asarray(f.user_data, dtype=np.float64)))}
    if "gps_time" in dims:
        sums["gps_time"] = float(np.sum(np.asarray(f.gps_time, dtype=np.float64)))
    if "red" in dims:
        rgb = np.stack([np.asarray(f.red), np.asarray(f.green), np.asarray(f.blue)], axis=1).astype(np.int64)
        shift = 8 if n and rgb.max() > 255 else 0
        sums["rgb"] = [float(v) for v in (rgb >> shift).sum(axis=0)]
    for d in f.point_format.extra_dimensions:
        a = np.asarray(f[d.name], dtype=np.float64)
        # Sums of the finite values (treeID uses a huge no-data value).
        fin = lambda v: float(np.sum(v[np.isfinite(v) & (np.abs(v) < 1e300)]))
        if a.ndim == 1:
            sums["extra:" + d.name] = fin(a)
        else:
            for k in range(a.shape[1]):
                sums["extra:%s_%d" % (d.name, k)] = fin(a[:, k])
    cls = np.asarray(f.classification, dtype=np.int64)
    hist = {str(int(c)): int(k) for c, k in zip(*np.unique(cls, return_counts=True))}
    out(path, n, xyz, sums, int(f.header.point_count), hist)


def npy(path):
    a = np.load(path)
    a2 = a.reshape(len(a), -1).astype(np.float64)
    sums = {"col%d" % k: float(np.sum(a2[:, k])) for k in range(a2.shape[1])}
    xyz = a2[:, :3] if a2.shape[1] >= 3 else np.zeros((len(a2), 3))
    out(path, len(a2), xyz, sums)


def binfile(path, cols):
    a = np.fromfile(path, dtype="<f4").reshape(-1, cols).astype(np.float64)
    sums = {"col%d" % k: float(np.sum(a[:, k])) for k in range(cols)}
    out(path, len(a), a[:, :3], sums)


def lzf(data, out_len):
    o = bytearray()
    i = 0
    while i < len(data):
        c = data[i]
        i += 1
        if c < 32:
            o += data[i:i + c + 1]
            i += c + 1
        else:
            ln = c >> 5
            if ln == 7:
                ln += data[i]
                i += 1
            ref = len(o) - ((c & 0x1F) << 8) - data[i] - 1
            i += 1
            for k in range(ln + 2):
                o.append(o[ref + k])
    assert len(o) == out_len, (len(o), out_len)
    return bytes(o)


def pcd(path):
    raw = open(path, "rb").read()
    h = {}
    pos = 0
    while True:
        e = raw.index(b"\n", pos)
        line = raw[pos:e].decode("ascii").strip()
        pos = e + 1
        if not line or line.startswith("#"):
            continue
        k, *v = line.split()
        h[k] = v
        if k == "DATA":
            break
    names, sizes, types = h["FIELDS"], [int(s) for s in h["SIZE"]], h["TYPE"]
    counts = [int(c) for c in h.get("COUNT", ["1"] * len(names))]
    n = int(h["WIDTH"][0]) * int(h.get("HEIGHT", ["1"])[0])
    code = {"F": "f", "I": "i", "U": "u"}
    dt = np.dtype([(nm if nm != "_" else "_pad%d" % i, "<%s%d" % (code[t], s), (c,) if c > 1 else ())
                   for i, (nm, s, t, c) in enumerate(zip(names, sizes, types, counts))])
    kind = h["DATA"][0]
    if kind == "ascii":
        rows = [l.split() for l in raw[pos:].decode("ascii").splitlines() if l.strip()][:n]
        # Parsed, then stored in the declared type (a PCL "F 4" ascii value is a float32).
        cols = {nm: np.array([float(r[i]) for r in rows]).astype("<%s%d" % (code[types[i]], sizes[i]))
                .astype(np.float64) for i, nm in enumerate(names) if counts[i] == 1}
    elif kind == "binary":
        arr = np.frombuffer(raw, dtype=dt, count=n, offset=pos)
        cols = {nm: arr[nm].astype(np.float64) for nm in dt.names}
    else:
        csize, usize = struct.unpack("<II", raw[pos:pos + 8])
        body = lzf(raw[pos + 8:pos + 8 + csize], usize)
        cols, off = {}, 0
        for nm, s, t, c in zip(names, sizes, types, counts):
            a = np.frombuffer(body, dtype="<%s%d" % (code[t], s), count=n * c, offset=off)
            off += n * c * s
            if c == 1:
                cols[nm] = a.astype(np.float64)
    low = {k.lower(): v for k, v in cols.items()}
    xyz = np.stack([low["x"], low["y"], low["z"]], axis=1)
    out(path, n, xyz, {}, n)


for p in sys.argv[1:]:
    lp = p.lower()
    if lp.endswith((".las", ".laz")):
        las(p)
    elif lp.endswith(".npy"):
        npy(p)
    elif lp.endswith(".pcd.bin"):
        binfile(p, 5)
    elif lp.endswith(".bin"):
        binfile(p, 4)
    elif lp.endswith(".pcd"):
        pcd(p)
