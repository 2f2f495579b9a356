#!/usr/bin/env python3
"""The network on LiDARs mounted turned about z, with and without the measured heading.

Each sequence is copied with every scan turned by a yaw (``data.kitti.turn_sequence``: the
LiDAR mounted turned by minus that yaw) and evaluated with ``regformer eval`` twice:
``--heading off`` (the network sees the scans as they come) and ``--heading auto`` (the
driving direction is measured on the first scans with GICP alone and the network's input
turned back; ``odometry.heading``). Fresh simulated towns are made with ``regformer simulate
--scene random --randomize`` from the given seeds (never trained on); real sequences can be
given as ROOT:SEQ.

    .venv/bin/python docs/adaptation/probes/turned_mounts.py --seeds 8721 8722 8723 8724 \\
        --yaws 180 90 -135 124 --gap 10 --refine none gicp --work .cache/turned \\
        --json docs/adaptation/turned_mounts.json

Prints one row per (sequence, yaw, refine, heading) and the pooled RR.
"""
import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())
sys.path.insert(0, str(HERE))

from regformer_ros.data.kitti import turn_sequence  # noqa: E402


def _regformer():
    return [sys.executable, "-m", "regformer_ros.cli.main"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="*", default=[],
                   help="fresh simulated towns (regformer simulate --scene random --randomize)")
    p.add_argument("--seq", nargs="*", default=[], metavar="ROOT:SEQ",
                   help="existing KITTI-layout sequences (with poses)")
    p.add_argument("--yaws", type=float, nargs="+", required=True,
                   help="one yaw (deg) per sequence, in order (seeds first, then --seq)")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--gap", type=int, default=10)
    p.add_argument("--refine", nargs="+", default=["none"], choices=["none", "gicp"])
    p.add_argument("--weights", default="default")
    p.add_argument("--work", default=".cache/turned")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    work = Path(args.work)
    sources = []
    for s in args.seeds:
        root = work / f"sim_{s}"
        if not (root / "poses" / "00.txt").is_file():
            subprocess.run(_regformer() + ["simulate", str(root), "--seq", "00", "--seed", str(s),
                                           "--frames", str(args.frames), "--scene", "random",
                                           "--randomize", "--quiet"], check=True, cwd=HERE)
        sources.append((f"seed {s}", root, "00"))
    for item in args.seq:
        root, seq = item.rsplit(":", 1)
        sources.append((item, Path(root), seq))
    if len(args.yaws) != len(sources):
        p.error(f"{len(args.yaws)} yaws for {len(sources)} sequences")
    rows, pooled = [], {}
    for (name, root, seq), yaw in zip(sources, args.yaws):
        slug = name.replace(" ", "_").replace("/", "_").replace(":", "_")
        turned = work / f"turned_{slug}_{yaw:g}"
        if not (turned / "poses" / "00.txt").is_file():
            turn_sequence(root, seq, yaw, turned, "00")
        for refine in args.refine:
            for heading in ("off", "auto"):
                out = turned / f"eval_{refine}_{heading}"
                cmd = _regformer() + ["eval", "--kitti", str(turned), "--seqs", "00", "--gap",
                                      str(args.gap), "--refine", refine, "--heading", heading,
                                      "--weights", args.weights, "--backend", "eager",
                                      "--no-progress", "--out", str(out)]
                if refine == "none":
                    cmd += ["--batch", "4"]
                r = subprocess.run(cmd, cwd=HERE, capture_output=True, text=True)
                if r.returncode != 0:
                    print(r.stdout[-2000:], r.stderr[-2000:])
                    return 1
                res = json.loads((out / "eval.json").read_text())
                row = "final" if refine == "gicp" else "0"
                lv = res["overall"]["levels"][row]
                rows.append({"sequence": name, "yaw_deg": yaw, "refine": refine,
                             "heading": heading,
                             "measured_deg": res["sequences"]["00"]["heading_deg"],
                             "pairs": lv["pairs"], "successes": lv["successes"], "rr": lv["rr"],
                             "rte_mean": lv["rte_mean"], "rre_mean": lv["rre_mean"]})
                k = (refine, heading)
                s, n = pooled.get(k, (0, 0))
                pooled[k] = (s + lv["successes"], n + lv["pairs"])
                print(f"{name:>14} turned {yaw:+7.1f}  refine {refine:<4}  heading {heading:<4} "
                      f"(used {rows[-1]['measured_deg']:+7.1f})  RR {100 * lv['rr']:6.2f} % "
                      f"({lv['successes']}/{lv['pairs']})", flush=True)
    print("pooled:")
    for (refine, heading), (s, n) in pooled.items():
        print(f"  refine {refine:<4} heading {heading:<4}: RR {100 * s / n:6.2f} % ({s}/{n})")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"gap": args.gap, "weights": args.weights, "rows": rows,
             "pooled": {f"{r}/{h}": {"successes": s, "pairs": n, "rr": s / n}
                        for (r, h), (s, n) in pooled.items()}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
