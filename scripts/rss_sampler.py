#!/usr/bin/env python3
"""RSS of every process of a running `tjy launch`, and the soak's summary.

  rss_sampler.py PID OUT.csv PERIOD_S   sample PID's children until PID exits
  rss_sampler.py --summarize DIR        DIR/rss.csv + launch.log + bag_info.json +
                                        report_summary.json -> DIR/soak.json (and stdout)
"""
import csv
import json
import os
import re
import sys
import time


def children(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def name_of(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read().split(b"\0")
    except OSError:
        return None
    argv = [a.decode(errors="replace") for a in argv if a]
    if "--entry" in argv:
        return argv[argv.index("--entry") + 1]
    if len(argv) > 2 and argv[1] == "bag":
        return "bag " + argv[2]
    return os.path.basename(argv[0]) if argv else None


def rss_kb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def sample(pid, out, period):
    t0 = time.time()
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "process", "pid", "rss_kb"])
        while os.path.exists(f"/proc/{pid}"):
            t = round(time.time() - t0, 1)
            rows = [("launcher", pid, rss_kb(pid))]
            rows += [(name_of(c), c, rss_kb(c)) for c in children(pid)]
            for name, p, kb in rows:
                if name and kb is not None:
                    w.writerow([t, name, p, kb])
            f.flush()
            time.sleep(period)


def lag_trend(d):
    """Per laser tile, the segmenter's lag (log time of /lidar/cloud_labeled minus that of
    the /lidar/cloud with the same stamp): its median over the first and the last fifth."""
    try:
        from mcap.reader import make_reader
    except ImportError:
        return "python package mcap not installed"
    import glob
    import struct

    seen = {"/lidar/cloud": {}, "/lidar/cloud_labeled": {}}
    for path in sorted(glob.glob(os.path.join(d, "bag", "*.mcap"))):
        with open(path, "rb") as f:
            for _, ch, m in make_reader(f).iter_messages(topics=list(seen)):
                # CDR: 4-byte encapsulation, then header.stamp (int32 sec, uint32 nanosec).
                sec, nsec = struct.unpack_from("<iI", m.data, 4)
                seen[ch.topic][(sec, nsec)] = m.log_time
    lags = [(t, (seen["/lidar/cloud_labeled"][k] - t) / 1e6)
            for k, t in sorted(seen["/lidar/cloud"].items(), key=lambda kv: kv[1]) if k in seen["/lidar/cloud_labeled"]]
    if len(lags) < 5:
        return {"tiles": len(lags)}
    fifth = len(lags) // 5
    med = lambda v: sorted(v)[len(v) // 2]
    return {
        "tiles": len(lags),
        "median_ms_first_fifth": round(med([l for _, l in lags[:fifth]]), 1),
        "median_ms_last_fifth": round(med([l for _, l in lags[-fifth:]]), 1),
        "max_ms": round(max(l for _, l in lags), 1),
    }


def summarize(d):
    per = {}
    with open(os.path.join(d, "rss.csv")) as f:
        for r in csv.DictReader(f):
            per.setdefault(r["process"], []).append((float(r["t_s"]), int(r["rss_kb"]) / 1024))
    procs = {}
    for name, s in sorted(per.items()):
        end = s[-1][0]
        # Warm-up: the first 5 minutes (models loaded, the UAV survey labelled, queues full).
        warm = [m for t, m in s if t >= 300] or [s[-1][1]]
        late = [m for t, m in s if t >= end - 300] or [s[-1][1]]
        procs[name] = {
            "samples": len(s),
            "seconds": end - s[0][0],
            "rss_mb_first": round(s[0][1], 1),
            "rss_mb_at_5min": round(warm[0], 1),
            "rss_mb_peak": round(max(m for _, m in s), 1),
            "rss_mb_peak_after_5min": round(max(warm), 1),
            "rss_mb_median_last_5min": round(sorted(late)[len(late) // 2], 1),
            "rss_mb_last": round(s[-1][1], 1),
        }
    log = open(os.path.join(d, "launch.log"), errors="replace").read()
    bag = json.load(open(os.path.join(d, "bag_info.json")))
    count = {t["name"]: t["message_count"] for t in bag["topics"]}
    raw = sum(n for t, n in count.items() if t.startswith("/ips2/"))
    sent = [int(x) for x in re.findall(r"drive finished.*?sent=(\d+)", log)]
    fuser_laser = [int(x) for x in re.findall(r"topic=/lidar/cloud_labeled tiles=(\d+)", log)]
    checks = {
        "drive_sim_sent": sent[0] if sent else None,
        "raw_ips2_recorded": raw,
        "lidar_tiles_published": count.get("/lidar/cloud", 0),
        "lidar_tiles_labelled": count.get("/lidar/cloud_labeled", 0),
        "fuser_laser_tiles": fuser_laser[0] if fuser_laser else None,
        "uav_tiles": count.get("/uav/cloud", 0),
        "uav_tiles_labelled": count.get("/uav/cloud_labeled", 0),
    }
    checks["no_loss"] = (
        checks["drive_sim_sent"] == raw
        and checks["lidar_tiles_published"] == checks["lidar_tiles_labelled"] == checks["fuser_laser_tiles"]
        and checks["uav_tiles"] == checks["uav_tiles_labelled"]
    )
    rep = json.load(open(os.path.join(d, "report_summary.json")))
    nodes = rep.get("bag", {}).get("ok", {}).get("nodes", [])
    lags = {n["node"]: n["lag"] for n in nodes if n.get("lag")}
    out = {"processes": procs, "messages": checks, "lags_ms": lags, "laser_lag_trend": lag_trend(d)}
    with open(os.path.join(d, "soak.json"), "w") as f:
        json.dump(out, f, indent=2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    if sys.argv[1] == "--summarize":
        summarize(sys.argv[2])
    else:
        sample(int(sys.argv[1]), sys.argv[2], float(sys.argv[3]))
