#!/usr/bin/env bash
# Bag throughput, ours beside the Python `mcap` reader and writer on the same files in
# the same run: for each compression (none, lz4, zstd) and each repeat,
#   1. `tjy bench bag`: the same message bytes written to a new file with plain write()
#      calls (what a writer through the page cache gets on this disk), then BagWriter
#      write (O_DIRECT; + finish; fsync timed apart), then the streaming reader into
#      PointCloud2 views (sum of x over every point), with the CPU time of each phase,
#   2. Python mcap reader on that same bag: iter_messages(), and iter_messages() with
#      each cloud decoded to a numpy view (np.frombuffer on the data field, sum of x),
#   3. Python mcap writer: the same messages (read from our bag), same chunk size and
#      compression, finish included, fsync timed apart.
# Reads follow the writes: the bag writer bypasses the page cache, so tjy's read comes
# from the disk, and the Python readers then find what it cached. Prints one JSON line per measurement
# and a table of medians at the end.
#
# Usage: scripts/bench_bag.sh [GB] [REPEATS] [POINTS]    (defaults 1.0 3 1000000)
#        TJY_BIN=path/to/tjy scripts/bench_bag.sh ...      (measure that binary)
# Needs .venv with mcap, lz4, zstandard, numpy (scripts/setup_peers.sh).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
GB=${1:-1.0}
REPS=${2:-3}
POINTS=${3:-1000000}
DIR=${TJY_BENCH_DIR:-/tmp}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/tjyroad/target}
# A private copy of the binary: the target dir is shared, and another checkout's build
# may replace release/tjy while this runs. TJY_BIN: use that binary instead of building.
TJY=$(mktemp /tmp/tjy_bench_bin_XXXXXX)
trap 'rm -f "$TJY"' EXIT
if [ -n "${TJY_BIN:-}" ]; then
    cp "$TJY_BIN" "$TJY"
else
    cargo build --release -p tjy >&2
    cp "$CARGO_TARGET_DIR/release/tjy" "$TJY"
fi
chmod +x "$TJY"
PY=${TJY_PYTHON:-.venv/bin/python}
OUT=$(mktemp /tmp/tjy_bench_bag_XXXXXX.jsonl)
need=$(python3 -c "print(int($GB * 2.2 * 1e9 / 1e6))")
avail=$(df -Pm "$DIR" | awk 'NR==2 {print $4}')
if [ "$avail" -lt "$need" ]; then
    echo "bench_bag: $DIR has ${avail} MB free, needs about ${need} MB" >&2
    exit 1
fi

PEER=$(cat <<'EOF'
import json, os, sys, time, glob
import numpy as np

def cloud_x(d):
    """Parse a PointCloud2 CDR (little-endian, XCDR1) up to its data field; return a
    numpy view of x over every point (no copy) and the point count."""
    pos = 4
    def align(n):
        nonlocal pos
        pos += (-(pos - 4)) % n
    def u32():
        nonlocal pos
        align(4)
        v = int.from_bytes(d[pos:pos + 4], "little")
        pos += 4
        return v
    def string():
        nonlocal pos
        n = u32()
        s = bytes(d[pos:pos + n - 1])
        pos += n
        return s
    u32(); u32(); string()              # stamp, frame_id
    height, width = u32(), u32()
    xoff = None
    for _ in range(u32()):
        name = string(); off = u32(); dt = d[pos]; pos += 1; u32()
        if name == b"x":
            if dt != 7:
                raise ValueError("x is not float32")
            xoff = off
    pos += 1                             # is_bigendian
    step, row_step = u32(), u32()
    n = u32()
    if n != row_step * height or width * step > row_step or xoff is None:
        raise ValueError("bad layout")
    dt = np.dtype({"names": ["x"], "formats": ["<f4"], "offsets": [xoff], "itemsize": step})
    x = np.ndarray((width * height,), dtype=dt, buffer=d, offset=pos)["x"]
    return x, width * height

def read(path, decode):
    from mcap.reader import make_reader
    t = time.perf_counter()
    n = total = 0
    sx = 0.0
    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages():
            n += 1
            total += len(m.data)
            if decode:
                x, _ = cloud_x(m.data)
                sx += float(x.sum(dtype=np.float64))
    s = time.perf_counter() - t
    return {"messages": n, "bytes": total, "s": s, "gb_s": total / s / 1e9, "sum_x": sx}

def messages(path, k):
    from mcap.reader import make_reader
    out = []
    with open(path, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages():
            out.append(bytes(m.data))
            if len(out) == k:
                break
    return out

def write(path, msgs, count, compression):
    from mcap.writer import Writer, CompressionType
    comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[compression]
    t = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4 << 20, compression=comp)
        w.start(profile="ros2", library="python mcap")
        sid = w.register_schema(name="sensor_msgs/msg/PointCloud2", encoding="ros2msg", data=b"")
        cid = w.register_channel(topic="/bench/cloud", message_encoding="cdr", schema_id=sid)
        t0 = 1_700_000_000_000_000_000
        for i in range(count):
            ts = t0 + i * 100_000_000
            w.add_message(cid, log_time=ts, publish_time=ts, data=msgs[i % len(msgs)], sequence=i)
        w.finish()
        s = time.perf_counter() - t
        f.flush()
        os.fsync(f.fileno())
    sf = time.perf_counter() - t
    total = sum(len(msgs[i % len(msgs)]) for i in range(count))
    return {"bytes": total, "file_bytes": os.path.getsize(path), "s": s, "gb_s": total / s / 1e9,
            "fsync_s": sf, "fsync_gb_s": total / sf / 1e9}

def ros2_read(path):
    """mcap_ros2's own CDR decoder (a full sensor_msgs/PointCloud2 object per message),
    then x of every point through np.frombuffer on its data field."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    t = time.perf_counter()
    n = total = 0
    sx = 0.0
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _c, m, msg in r.iter_decoded_messages():
            n += 1
            total += len(m.data)
            xoff = next(fl.offset for fl in msg.fields if fl.name == "x")
            dt = np.dtype({"names": ["x"], "formats": ["<f4"], "offsets": [xoff], "itemsize": msg.point_step})
            x = np.frombuffer(msg.data, dtype=dt, count=msg.width * msg.height)["x"]
            sx += float(x.sum(dtype=np.float64))
    s = time.perf_counter() - t
    return {"messages": n, "bytes": total, "s": s, "gb_s": total / s / 1e9, "sum_x": sx}

cmd = sys.argv[1]
if cmd == "read":
    print(json.dumps(read(sys.argv[2], sys.argv[3] == "1")))
elif cmd == "write":
    src, dst, count, comp = sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
    print(json.dumps(write(dst, messages(src, 4), count, comp)))
elif cmd == "ros2":
    print(json.dumps(ros2_read(sys.argv[2])))
EOF
)

emit() { # kind compression rep json
    python3 -c 'import json,sys; d=json.loads(sys.argv[4]); d.update(kind=sys.argv[1], compression=sys.argv[2], rep=int(sys.argv[3])); print(json.dumps(d))' "$@" | tee -a "$OUT"
}

for rep in $(seq "$REPS"); do
    for comp in none lz4 zstd; do
        ours=$("$TJY" bench bag --gb "$GB" --points "$POINTS" --compression "$comp" --keep --dir "$DIR" --json)
        bag=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["bag"])' "$ours")
        count=$(python3 -c 'import json,sys; print(json.loads(sys.argv[1])["messages"])' "$ours")
        mcap=$(ls "$bag"/*.mcap | head -1)
        emit tjy "$comp" "$rep" "$ours"
        emit py_read "$comp" "$rep" "$("$PY" -c "$PEER" read "$mcap" 0)"
        emit py_read_numpy "$comp" "$rep" "$("$PY" -c "$PEER" read "$mcap" 1)"
        emit py_read_ros2 "$comp" "$rep" "$("$PY" -c "$PEER" ros2 "$mcap")"
        emit py_write "$comp" "$rep" "$("$PY" -c "$PEER" write "$mcap" "$DIR/tjy_bench_py_$$.mcap" "$count" "$comp")"
        rm -f "$DIR/tjy_bench_py_$$.mcap"
        rm -rf "$bag"
    done
done

python3 - "$OUT" <<'EOF'
import json, sys, statistics as st
rows = [json.loads(l) for l in open(sys.argv[1])]
def med(kind, comp, key):
    v = [r[key] for r in rows if r["kind"] == kind and r["compression"] == comp and r.get(key) is not None]
    return st.median(v) if v else float("nan")
print()
print("median GB/s over %d repeats (10^9 message bytes per second)" % max(r["rep"] for r in rows))
print("| compression | raw write() | tjy write | (user / sys s) | tjy write+fsync | py mcap write | ratio | tjy read | (user / sys s) | py iter_messages | py + numpy x | py mcap_ros2 + numpy x | ratio (vs numpy x) | file bytes |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for c in ["none", "lz4", "zstd"]:
    tw, twf, pw = med("tjy", c, "write_gb_s"), med("tjy", c, "write_fsync_gb_s"), med("py_write", c, "gb_s")
    tr, pr, pn = med("tjy", c, "read_gb_s"), med("py_read", c, "gb_s"), med("py_read_numpy", c, "gb_s")
    rw, p2 = med("tjy", c, "raw_write_gb_s"), med("py_read_ros2", c, "gb_s")
    wu, ws = med("tjy", c, "write_cpu_user_s"), med("tjy", c, "write_cpu_sys_s")
    ru, rs = med("tjy", c, "read_cpu_user_s"), med("tjy", c, "read_cpu_sys_s")
    fb = med("tjy", c, "file_bytes")
    print(f"| {c} | {rw:.2f} | {tw:.2f} | {wu:.2f} / {ws:.2f} | {twf:.2f} | {pw:.2f} | {tw/pw:.1f}x | {tr:.2f} | {ru:.2f} / {rs:.2f} | {pr:.2f} | {pn:.2f} | {p2:.2f} | {tr/pn:.1f}x | {fb:.0f} |")
print(f"\nraw results: {sys.argv[1]}")
EOF
