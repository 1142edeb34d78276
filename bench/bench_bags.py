"""bench-bags: the bag recorder, writer, reader and player, measured beside
their reference in the same run (docs/bags.md "Benchmark").

(i)   sustained recording: `bench_bags publish` sends the full topic set
      (224x224 rgb8 camera + the other nine topics) at 30 Hz for --seconds
      through real DDS on loopback; recorder_node (release, zstd) records it.
      dropped = messages published - messages in the bag (all topics),
      plus the recorder's own queue drops.
(ii)  writer throughput: `bench_bags write` writes a 20 s mix flat out in
      process (messages encoded beforehand; MB/s of message bytes, finish
      included), for none / lz4 / zstd; write_mb_per_s is zstd, the
      recorder's default.
(iii) reader throughput on the same zstd bag: ours (`bench_bags read`:
      read + decode every message into its visdyn_msgs type) beside PyPI
      rosbags (AnyReader over the bag + deserialize_cdr of every message,
      typestore built from the bag's schemas). ratio = ours / rosbags, MB/s
      of message bytes. read_mb_per_s is the reader's default: one thread
      (read_threads) reads, decompresses, parses and decodes; also
      reported: 2 threads (one reads and decompresses chunks ahead, the
      caller parses and decodes) and 3 (two decompress alternate chunks).
      Rosbags runs in one thread (its zstd is C, its images numpy views).
      The four are run in turn in each repetition (same load).
(iv)  player timing at x1: player_node plays the bag recorded in (i) (10 s)
      and reports, per publish of a bag message (the player's own /clock
      apart), the time just before its write call minus its scheduled time
      (bag log time offset / rate from the start); a recorder beside it gives
      the receive-side spacing error (includes the recorder's ~1 kHz polling).
Medians of --reps repetitions. Prints lines, ends with ONE JSON line, writes
bench/results/bags.json. Usage: python bench/bench_bags.py [--reps 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from report import Stamp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def bin_path(name: str) -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "release" / name


def run_json(args: list[str], env=None, timeout=600) -> dict:
    res = subprocess.run(args, capture_output=True, text=True, env=env, timeout=timeout)
    if res.returncode != 0:
        raise SystemExit(f"{args[0]} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def runs(xs: list[float], digits: int = 0) -> str:
    return ", ".join(f"{x:.{digits}f}" for x in xs)


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round((len(s) - 1) * q)))] if s else float("nan")


def recorder(env, out: Path, *params: str) -> subprocess.Popen:
    args = [str(bin_path("recorder_node")), "--ros-args", "-p", f"output:={out}"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(
        args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def stop(rec: subprocess.Popen) -> dict:
    rec.send_signal(signal.SIGINT)
    out, err = rec.communicate(timeout=60)
    if rec.returncode != 0:
        raise SystemExit(f"recorder_node failed:\n{err[-3000:]}")
    return json.loads(out.strip().splitlines()[-1])


def sustained(tmp: Path, seconds: float, domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    bag = tmp / "sustained"
    rec = recorder(env, bag)
    time.sleep(1.5)
    pub = run_json([str(bin_path("bench_bags")), "publish", "--seconds", str(seconds)], env=env)
    time.sleep(0.5)
    summary = stop(rec)
    info = run_json([str(bin_path("bag_info")), str(bag)])
    published = sum(pub["published"].values())
    missing = {
        t: n - info["topics"].get(t, 0)
        for t, n in pub["published"].items()
        if n != info["topics"].get(t, 0)
    }
    return {
        "bag": bag,
        "published": published,
        "recorded": info["messages"],
        "dropped": published - info["messages"] + summary["dropped"],
        "recorder_queue_dropped": summary["dropped"],
        "lost_in_transport": summary.get("lost_in_transport", 0),
        "missing_per_topic": missing,
        "publisher_overrun_s": pub["overrun_s"],
    }


def write_rates(tmp: Path, reps: int) -> dict:
    out = {}
    for comp in ("none", "lz4", "zstd"):
        rates, ratio = [], None
        for r in range(reps):
            d = tmp / f"write_{comp}_{r}"
            res = run_json(
                [
                    str(bin_path("bench_bags")),
                    "write",
                    str(d),
                    "--seconds",
                    "20",
                    "--compression",
                    comp,
                ]
            )
            rates.append(res["mb_per_s"])
            ratio = res["file_bytes"] / res["message_bytes"]
            if not (comp == "zstd" and r == 0):
                shutil.rmtree(d)
        out[comp] = {"mb_per_s": statistics.median(rates), "runs": rates, "size_ratio": ratio}
        msg = f"  write {comp:5s}: {out[comp]['mb_per_s']:8.1f} MB/s (runs {runs(rates)};"
        print(f"{msg} file/message bytes {ratio:.2f})")
    return out


def rosbags_read(bag: Path) -> dict:
    from rosbags.highlevel import AnyReader
    from test_bags_outside_readers import schemas_of, typestore_from_schemas

    store = typestore_from_schemas(schemas_of(bag))
    t = time.perf_counter()
    n = nbytes = 0
    with AnyReader([bag], default_typestore=store) as reader:
        for conn, _ts, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)
            n += 1
            nbytes += len(raw)
    secs = time.perf_counter() - t
    return {
        "messages": n,
        "message_bytes": nbytes,
        "seconds": secs,
        "mb_per_s": nbytes / 1e6 / secs,
    }


READ_THREADS = (0, 1, 2)


def read_rates(bag: Path, reps: int) -> dict:
    """Ours with 0 reader threads (the default: all in one thread), 1 (it
    reads and decompresses the next chunks while the caller parses and
    decodes) and 2 (two threads decompress alternate chunks), then rosbags:
    one round of the four per repetition, so all see the same load."""
    ours: dict[int, list[dict]] = {k: [] for k in READ_THREADS}
    theirs = []
    for _ in range(reps):
        for k in READ_THREADS:
            cmd = [str(bin_path("bench_bags")), "read", str(bag), "--read-threads", str(k)]
            ours[k].append(run_json(cmd))
        theirs.append(rosbags_read(bag))
    for k in READ_THREADS:
        assert ours[k][0]["messages"] == theirs[0]["messages"], (ours[k][0], theirs[0])
        assert all(x["undecodable"] == 0 and x["decoded"] for x in ours[k])
    r = statistics.median(x["mb_per_s"] for x in theirs)
    med = {k: statistics.median(x["mb_per_s"] for x in ours[k]) for k in READ_THREADS}
    for k in READ_THREADS:
        rates = [x["mb_per_s"] for x in ours[k]]
        print(
            f"  read ours, {k} reader threads: {med[k]:8.1f} MB/s, {med[k] / r:.2f}x "
            f"(runs {runs(rates)})"
        )
    print(f"  read rosbags: {r:8.1f} MB/s (runs {runs([x['mb_per_s'] for x in theirs])})")
    return {
        "ours_mb_per_s": med[0],
        "ours_mb_per_s_by_threads": med,
        "rosbags_mb_per_s": r,
        "ratio": med[0] / r,
        "messages": ours[0][0]["messages"],
    }


def play_jitter(bag: Path, reps: int, seconds: float, domain: int, tmp: Path) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    p99s, p50s, maxes, recv_p99 = [], [], [], []
    for r in range(reps):
        report = tmp / f"timing_{r}.json"
        again = tmp / f"replayed_{r}"
        rec = recorder(env, again, "topics:=/camera/image_raw")
        time.sleep(1.5)
        subprocess.run(
            [
                str(bin_path("player_node")),
                "--ros-args",
                "-p",
                f"bag:={bag}",
                "-p",
                "rate:=1.0",
                "-p",
                f"timing_report:={report}",
                "-p",
                "delay:=1.0",
                "-p",
                f"duration:={seconds}",
            ],
            env=env,
            capture_output=True,
            timeout=seconds * 3 + 60,
            check=True,
        )
        stop(rec)
        s = json.loads(report.read_text())["summary"]
        p99s.append(s["schedule_error_p99_ms"])
        p50s.append(s["schedule_error_p50_ms"])
        maxes.append(s["schedule_error_max_ms"])
        recv_p99.append(receive_spacing_p99_ms(bag, again))
        per_topic = s.get("schedule_error_p99_ms_per_topic", {})
        print(
            "    p99 per topic (ms): "
            + ", ".join(f"{t} {v:.2f}" for t, v in sorted(per_topic.items()))
        )
        writes = s.get("write_call_p99_ms_per_topic", {})
        print(
            "    write call p99 per topic (ms): "
            + ", ".join(f"{t} {v:.2f}" for t, v in sorted(writes.items()))
        )
        shutil.rmtree(again)
    p50, p99 = statistics.median(p50s), statistics.median(p99s)
    print(f"  play x1 publish error p50 {p50:.3f} ms, p99 {p99:.3f} ms (runs {runs(p99s, 3)})")
    print(
        f"  max {max(maxes):.2f} ms; receive spacing error p99 {statistics.median(recv_p99):.3f} ms"
    )
    return {
        "p99_ms": statistics.median(p99s),
        "p50_ms": statistics.median(p50s),
        "max_ms": max(maxes),
        "runs_p99_ms": p99s,
        "receive_p99_ms": statistics.median(recv_p99),
    }


def receive_spacing_p99_ms(original: Path, again: Path) -> float:
    from mcap.reader import make_reader

    def frames(bag: Path) -> dict[bytes, int]:
        out = {}
        for f in sorted(bag.glob("*.mcap")):
            with f.open("rb") as fh:
                for _s, ch, m in make_reader(fh).iter_messages():
                    if ch.topic == "/camera/image_raw":
                        out[bytes(m.data[4:12])] = m.log_time
        return out

    a, b = frames(original), frames(again)
    common = sorted(set(a) & set(b), key=lambda k: a[k])
    if len(common) < 2:
        return float("nan")
    k0 = common[0]
    errs = [abs((b[k] - b[k0]) - (a[k] - a[k0])) * 1e-6 for k in common]
    return pct(errs, 0.99)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=25.0, help="sustained recording")
    ap.add_argument("--play-seconds", type=float, default=10.0)
    args = ap.parse_args()
    for b in ("recorder_node", "player_node", "bench_bags", "bag_info"):
        if not bin_path(b).exists():
            raise SystemExit(
                f"{bin_path(b)} missing: "
                "cargo build --release -p visdyn_bag_tools -p visdyn-bags --bins"
            )
    stamp = Stamp()
    tmp = Path(tempfile.mkdtemp(prefix="visdyn_bench_bags_"))
    try:
        load = f"load {stamp.load_1min_start:.2f} (1 min avg), {os.cpu_count()} cpus"
        print(f"bench-bags: reps {args.reps}, {load}")
        print(
            f"(i) sustained recording: 224x224 rgb8 at 30 Hz + 9 topics, {args.seconds:.0f} s, zstd"
        )
        sus = sustained(tmp, args.seconds, 91)
        print(
            f"  published {sus['published']}, recorded {sus['recorded']}, dropped {sus['dropped']}"
        )
        print(
            f"  (queue {sus['recorder_queue_dropped']}, lost in transport "
            f"{sus['lost_in_transport']}, missing per topic {sus['missing_per_topic']})"
        )
        print("(ii) writer flat out, 20 s mix in process")
        w = write_rates(tmp, args.reps)
        print("(iii) reader vs rosbags on the zstd bag of (ii)")
        rd = read_rates(tmp / "write_zstd_0", args.reps)
        print(f"(iv) player x1 on the bag of (i), first {args.play_seconds:.0f} s")
        short = tmp / "short"
        shutil.copytree(sus["bag"], short)
        pj = play_jitter(short, args.reps, args.play_seconds, 92, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {
        "write_mb_per_s": round(w["zstd"]["mb_per_s"], 1),
        "write_compression": "zstd",
        "write_mb_per_s_lz4": round(w["lz4"]["mb_per_s"], 1),
        "write_mb_per_s_none": round(w["none"]["mb_per_s"], 1),
        "dropped": sus["dropped"],
        "recorded_messages": sus["recorded"],
        "read_mb_per_s": round(rd["ours_mb_per_s"], 1),
        "rosbags_read_mb_per_s": round(rd["rosbags_mb_per_s"], 1),
        "read_ratio_vs_rosbags": round(rd["ratio"], 2),
        "read_threads": 1,
        "read_mb_per_s_2_threads": round(rd["ours_mb_per_s_by_threads"][1], 1),
        "read_ratio_vs_rosbags_2_threads": round(
            rd["ours_mb_per_s_by_threads"][1] / rd["rosbags_mb_per_s"], 2
        ),
        "read_mb_per_s_3_threads": round(rd["ours_mb_per_s_by_threads"][2], 1),
        "read_ratio_vs_rosbags_3_threads": round(
            rd["ours_mb_per_s_by_threads"][2] / rd["rosbags_mb_per_s"], 2
        ),
        "play_jitter_p99_ms": round(pj["p99_ms"], 3),
        "play_jitter_p50_ms": round(pj["p50_ms"], 3),
        "play_receive_jitter_p99_ms": round(pj["receive_p99_ms"], 3),
        "reps": args.reps,
        "sustained_seconds": args.seconds,
        "image": "224x224 rgb8",
    }
    stamp.finish("bags", result)


if __name__ == "__main__":
    main()
